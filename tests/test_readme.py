"""The README is a front page: short, its plot, a two-command quickstart that CI runs, and links
to pages that exist."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")


def section(title: str) -> str:
    match = re.search(rf"^## {re.escape(title)}\n(.*?)(?=^## |\Z)", README, re.S | re.M)
    assert match, title
    return match.group(1)


def test_the_readme_is_a_front_page():
    assert len(README.splitlines()) <= 150
    for title in ("Quickstart", "Master and slave in two terminals", "Key measured figures",
                  "Where to go next"):
        section(title)


def test_the_demo_plot_is_embedded_and_committed():
    (image,) = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", README)
    path = ROOT / image
    assert image.startswith("docs/img/") and path.read_bytes()[:4] == b"\x89PNG"
    assert path.stat().st_size < 200_000
    tracked = subprocess.run(["git", "ls-files", "--error-unmatch", image], cwd=ROOT,
                             capture_output=True, text=True)
    assert tracked.returncode == 0, f"{image} is not committed"


def test_the_quickstart_is_two_commands_and_ci_runs_them():
    (block,) = re.findall(r"```bash\n(.*?)```", section("Quickstart"), re.S)[:1]
    commands = [line.split("#")[0].strip() for line in block.strip().splitlines()]
    assert len(commands) == 2
    install, test = commands
    install_step, main_job = (part.strip() for part in install.split("&&"))
    assert main_job == "python -m sim demo"
    ci = (ROOT / ".ci" / "run").read_text()
    assert re.search(rf"# README: install\n{re.escape(install_step)}\n", ci), ci
    assert re.search(rf"# README: test\n{re.escape(test)}\n", ci), ci


def test_every_key_figure_has_its_command():
    rows = [line for line in section("Key measured figures").splitlines()
            if line.startswith("| ") and not line.startswith(("| What", "|---"))]
    assert len(rows) >= 5
    for row in rows:
        command = row.rstrip(" |").rsplit("|", 1)[1].strip()
        assert re.fullmatch(r"`(sudo )?python [^`]+`", command), row


# Pages another change adds (the CAN backend's page, the loops' timing, recordings): drop a name
# from here once its page is in the repository.
PENDING: set[str] = set()


def test_the_links_of_the_readme_and_the_docs_resolve():
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    for page in pages:
        text = page.read_text(encoding="utf-8")
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text):
            if re.match(r"[a-z]+://", target):
                continue
            path = (page.parent / target).resolve()
            relative = path.relative_to(ROOT).as_posix() if path.is_relative_to(ROOT) else target
            if relative in PENDING and not path.exists():
                continue
            assert path.exists(), f"{page.relative_to(ROOT)} links to a missing {target}"


def test_the_code_cites_the_architecture_page_that_is_in_the_repository():
    assert (ROOT / "docs" / "architecture.md").is_file()
    cited = subprocess.run(["git", "grep", "-l", "ARCHITECTURE.md", "--", "common", "sim",
                            "slave", "master", "deploy", "bench", "docs"], cwd=ROOT,
                           capture_output=True, text=True)
    assert cited.stdout == "", cited.stdout


def test_the_configuration_examples_load():
    """Every TOML example of docs/configuration.md is a valid node or experiment config."""
    import tempfile

    from common.robots import load_node_setup
    from sim.config import load_config
    from sim.hal import scenario_from

    text = (ROOT / "docs" / "configuration.md").read_text(encoding="utf-8")
    examples = re.findall(r"```toml\n(.*?)```", text, re.S)
    assert len(examples) >= 3
    node_example, *experiment_examples = examples
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "node.toml"
        path.write_text(node_example)
        node, sim, _ = load_node_setup(path)
        assert node.law == "four-channel" and scenario_from(node, sim).operator.target_force == 6
        for i, example in enumerate(experiment_examples):
            path = Path(tmp) / f"experiment{i}.toml"
            path.write_text(example)
            load_config(path)
