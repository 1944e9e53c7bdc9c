"""Checks of the deployment kit in deploy/: Zenoh configs, ACL, certificates, scripts, units.

Nothing here opens a Zenoh session or sends network traffic: the configs are only parsed
(``zenoh.Config.from_file``), the access-control list is evaluated here rule by rule with
Zenoh's documented semantics, certificates are made offline into a temporary directory, and the
shell scripts are only syntax-checked or asked for ``--help``.
"""

from __future__ import annotations

import configparser
import ipaddress
import json
import logging
import os
import re
import shlex
import shutil
import subprocess
import textwrap
from pathlib import Path

import pytest
import zenoh

from common.transport import Keys, Side, ZenohSettings, validate_endpoint

ROOT = Path(__file__).resolve().parent.parent
DEPLOY = ROOT / "deploy"
ZENOH_DIR = DEPLOY / "zenoh"
SYSTEMD_DIR = DEPLOY / "systemd"
MAKE_CERTS = DEPLOY / "tls" / "make-certs.sh"
SETUP_CAN = DEPLOY / "can" / "setup-can.sh"

ROBOT = "paper_2dof"
SLAVE_ADDRESS = "192.0.2.10:7447"  # the documentation-range placeholder of the configs
CONFIG_NAMES = ("slave", "master", "slave-tls", "master-tls")
TLS_DIR = "/etc/twoport/tls/"
ACL_MESSAGES = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)
FLOWS = ("ingress", "egress")
RT_FLAGS_WITH_VALUE = {
    "--config",
    "--hardware",
    "--robot",
    "--duration",
    "--record",
    "--realtime-priority",
    "--cpu",
    "--io-cpu",
    "--spin-us",
    "--log-level",
}
RT_FLAGS_SWITCH = {"--lock-memory"}


@pytest.fixture(autouse=True)
def _no_zenoh_session(monkeypatch: pytest.MonkeyPatch) -> None:
    """Any attempt to open a session fails the test (parsing configs needs none)."""

    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError("tests/test_deploy.py must not open a Zenoh session")

    monkeypatch.setattr(zenoh, "open", refuse)


def config_path(name: str) -> Path:
    return ZENOH_DIR / f"{name}.json5"


def load(name: str) -> zenoh.Config:
    return zenoh.Config.from_file(str(config_path(name)))


def get(config: zenoh.Config, key: str) -> object:
    return json.loads(config.get_json(key))


def side_of(name: str) -> Side:
    return Side(name.split("-")[0])


def endpoints(config: zenoh.Config) -> list[str]:
    listen = get(config, "listen/endpoints")
    connect = get(config, "connect/endpoints")
    assert isinstance(listen, list) and isinstance(connect, list)
    return listen + connect


def key_exprs_in(node: object) -> list[str]:
    """Every string under a ``key_exprs`` key anywhere in a parsed config."""
    found: list[str] = []
    if isinstance(node, dict):
        for key, value in node.items():
            if key == "key_exprs":
                found.extend(value)
            else:
                found.extend(key_exprs_in(value))
    elif isinstance(node, list):
        for item in node:
            found.extend(key_exprs_in(item))
    return found


# Zenoh configs ------------------------------------------------------------------------------


def test_the_four_configs_are_there() -> None:
    assert sorted(p.stem for p in ZENOH_DIR.glob("*.json5")) == sorted(CONFIG_NAMES)


@pytest.mark.parametrize("name", CONFIG_NAMES)
def test_config_parses_peer_mode_without_scouting(name: str) -> None:
    config = load(name)
    assert get(config, "mode") == "peer"
    assert get(config, "scouting/multicast/enabled") is False
    assert get(config, "scouting/gossip/enabled") is False


@pytest.mark.parametrize("name", CONFIG_NAMES)
def test_config_loads_through_the_transport_without_warnings(
    name: str, caplog: pytest.LogCaptureFixture
) -> None:
    """What ``--zenoh-config FILE`` does, short of opening the session."""
    settings = ZenohSettings.for_side(side_of(name), config_file=str(config_path(name)))
    with caplog.at_level(logging.WARNING, logger="common.transport"):
        config = settings.to_config()
    assert [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING] == []
    assert get(config, "scouting/multicast/enabled") is False


@pytest.mark.parametrize("protocol", ["tcp", "tls"])
def test_slave_listens_and_master_connects_to_it(protocol: str) -> None:
    suffix = "" if protocol == "tcp" else "-tls"
    slave, master = load(f"slave{suffix}"), load(f"master{suffix}")
    expected = [f"{protocol}/{SLAVE_ADDRESS}"]
    assert get(slave, "listen/endpoints") == expected
    assert get(slave, "connect/endpoints") == []
    assert get(master, "listen/endpoints") == []  # explicit: Zenoh's peer default listens
    assert get(master, "connect/endpoints") == expected
    assert get(slave, "transport/link/protocols") == [protocol]
    assert get(master, "transport/link/protocols") == [protocol]


@pytest.mark.parametrize("name", CONFIG_NAMES)
def test_endpoints_are_well_formed_documentation_addresses(name: str) -> None:
    for endpoint in endpoints(load(name)):
        validate_endpoint(endpoint)
        host = endpoint.split("/", 1)[1].rsplit(":", 1)[0]
        assert ipaddress.ip_address(host) in ipaddress.ip_network("192.0.2.0/24"), endpoint


@pytest.mark.parametrize("name", CONFIG_NAMES)
def test_settings_shared_by_both_hosts_match(name: str) -> None:
    """Lease, keep-alive, lowlatency and qos must agree between the two ends of the link."""
    peer_name = name.replace("slave", "@").replace("master", "slave").replace("@", "master")
    config, peer = load(name), load(peer_name)
    for key in (
        "transport/link/tx/lease",
        "transport/link/tx/keep_alive",
        "transport/unicast/lowlatency",
        "transport/unicast/qos/enabled",
        "transport/link/protocols",
    ):
        assert get(config, key) == get(peer, key), key
    # The QoS transport stays on: the state publishers rely on REAL_TIME and DROP.
    assert get(config, "transport/unicast/lowlatency") is False
    assert get(config, "transport/unicast/qos/enabled") is True


@pytest.mark.parametrize("name", ["slave-tls", "master-tls"])
def test_tls_configs_use_only_tls_with_mutual_authentication(name: str) -> None:
    config = load(name)
    eps = endpoints(config)
    assert eps and all(ep.startswith("tls/") for ep in eps)
    tls = get(config, "transport/link/tls")
    assert isinstance(tls, dict)
    assert tls["enable_mtls"] is True
    assert tls["root_ca_certificate"] == TLS_DIR + "ca.crt"
    assert tls["verify_name_on_connect"] is not False
    role = side_of(name).value
    direction = "listen" if role == "slave" else "connect"
    assert tls[f"{direction}_certificate"] == f"{TLS_DIR}{role}.crt"
    assert tls[f"{direction}_private_key"] == f"{TLS_DIR}{role}.key"


@pytest.mark.parametrize("name", ["slave", "master"])
def test_plain_configs_use_only_tcp(name: str) -> None:
    eps = endpoints(load(name))
    assert eps and all(ep.startswith("tcp/") for ep in eps)


# Access control -----------------------------------------------------------------------------


def acl_of(name: str) -> dict:
    acl = get(load(name), "access_control")
    assert isinstance(acl, dict)
    return acl


def acl_decision(acl: dict, cert_cn: str, flow: str, message: str, key: str) -> str:
    """Zenoh 1.x's decision for one message of a TLS peer whose certificate has ``cert_cn``.

    Subjects match when each property they list matches (only the certificate common name is
    known here; the configs list no other property). A message is denied if a deny rule of a
    matching policy includes its key, else allowed if the default is allow or an allow rule
    includes it; a peer that matches no subject gets the default.
    """
    if not acl["enabled"]:
        return "allow"
    subjects = {
        s["id"]
        for s in acl["subjects"]
        if s.get("cert_common_names") is None or cert_cn in s["cert_common_names"]
    }
    rules = {rule["id"]: rule for rule in acl["rules"]}
    applicable = [
        rules[rule_id]
        for policy in acl["policies"]
        if subjects & set(policy["subjects"])
        for rule_id in policy["rules"]
    ]
    if not applicable:
        return acl["default_permission"]
    target = zenoh.KeyExpr(key)

    def hit(permission: str) -> bool:
        return any(
            rule["permission"] == permission
            and message in rule["messages"]
            and flow in (rule.get("flows") or FLOWS)
            and any(zenoh.KeyExpr(k).includes(target) for k in rule["key_exprs"])
            for rule in applicable
        )

    if hit("deny"):
        return "deny"
    if acl["default_permission"] == "allow" or hit("allow"):
        return "allow"
    return "deny"


def twoport_traffic(side: Side, keys: Keys) -> set[tuple[str, str, str]]:
    """(flow, message, key) of everything a twoport process of ``side`` exchanges with its
    peer, as seen from ``side``: what common.transport.Link declares and publishes."""
    mine, theirs = side, side.peer
    traffic: set[tuple[str, str, str]] = set()
    for key in (keys.state(mine), keys.status(mine)):
        traffic.add(("egress", "put", key))  # my publications
        traffic.add(("ingress", "declare_subscriber", key))  # the peer subscribes to them
    for key in (keys.state(theirs), keys.status(theirs)):
        traffic.add(("ingress", "put", key))
        traffic.add(("egress", "declare_subscriber", key))
    traffic.add(("egress", "liveliness_token", keys.alive(mine)))
    traffic.add(("ingress", "liveliness_token", keys.alive(theirs)))
    for message in ("declare_liveliness_subscriber", "liveliness_query"):
        traffic.add(("egress", message, keys.alive(theirs)))
        traffic.add(("ingress", message, keys.alive(mine)))
    return traffic


def acl_spec(side: Side) -> list[tuple[str, str, str]]:
    """What the ACL is meant to allow, as (flow, message, key expression) seen from ``side``:
    each side puts on its own ``teleop/<robot>/<side>/**`` and subscribes to the peer's; each
    declares its own liveliness token and watches (subscriber, query) the peer's."""
    prefix = f"teleop/{ROBOT}"
    mine, theirs = side.value, side.peer.value
    spec = [
        ("egress", "put", f"{prefix}/{mine}/**"),
        ("ingress", "put", f"{prefix}/{theirs}/**"),
        ("egress", "declare_subscriber", f"{prefix}/{theirs}/**"),
        ("ingress", "declare_subscriber", f"{prefix}/{mine}/**"),
        ("egress", "liveliness_token", f"{prefix}/{mine}/alive"),
        ("ingress", "liveliness_token", f"{prefix}/{theirs}/alive"),
    ]
    for message in ("declare_liveliness_subscriber", "liveliness_query"):
        spec.append(("egress", message, f"{prefix}/{theirs}/alive"))
        spec.append(("ingress", message, f"{prefix}/{mine}/alive"))
    return spec


def meant_to_allow(side: Side, flow: str, message: str, key: str) -> bool:
    return any(
        (f, m) == (flow, message) and zenoh.KeyExpr(k).includes(zenoh.KeyExpr(key))
        for f, m, k in acl_spec(side)
    )


def candidate_keys() -> list[str]:
    keys = []
    for robot in (ROBOT, "other_robot"):
        k = Keys(robot)
        keys += [k.state(s) for s in Side] + [k.status(s) for s in Side]
        keys += [k.alive(s) for s in Side]
    return keys + [f"teleop/{ROBOT}/master/extra", f"teleop/{ROBOT}/config", "demo/example"]


@pytest.mark.parametrize("name", ["slave-tls", "master-tls"])
def test_acl_is_default_deny_and_well_formed(name: str) -> None:
    acl = acl_of(name)
    assert acl["enabled"] is True
    assert acl["default_permission"] == "deny"
    for section in ("rules", "subjects", "policies"):
        assert acl[section], f"{section} must not be empty (Zenoh requires all three)"
        ids = [item["id"] for item in acl[section] if item.get("id") is not None]
        assert len(ids) == len(set(ids)), f"duplicate ids in {section}"
    rule_ids = {rule["id"] for rule in acl["rules"]}
    subject_ids = {subject["id"] for subject in acl["subjects"]}
    used: set[str] = set()
    for policy in acl["policies"]:
        assert policy["rules"] and set(policy["rules"]) <= rule_ids
        assert policy["subjects"] and set(policy["subjects"]) <= subject_ids
        used |= set(policy["rules"])
    assert used == rule_ids, "every rule should be used by a policy"
    for rule in acl["rules"]:
        assert rule["permission"] == "allow"
        assert rule["messages"] and set(rule["messages"]) <= set(ACL_MESSAGES)
        assert rule["flows"] and set(rule["flows"]) <= set(FLOWS)
    for subject in acl["subjects"]:
        assert subject["cert_common_names"], "subjects are identified by certificate name"


@pytest.mark.parametrize("name", ["slave-tls", "master-tls"])
def test_tls_configs_name_only_teleop_keys_of_the_robot(name: str) -> None:
    parsed = json.loads(str(load(name)))
    found = key_exprs_in(parsed)
    assert found
    for key_expr in found:
        assert key_expr.startswith(f"teleop/{ROBOT}/"), key_expr
        zenoh.KeyExpr(key_expr)  # a valid key expression


@pytest.mark.parametrize("name", ["slave-tls", "master-tls"])
def test_acl_allows_exactly_the_twoport_traffic(name: str) -> None:
    side = side_of(name)
    acl = acl_of(name)
    peer_cn = f"twoport-{side.peer.value}-{ROBOT}"
    # Everything the processes really exchange passes ...
    for flow, message, key in sorted(twoport_traffic(side, Keys(ROBOT))):
        assert meant_to_allow(side, flow, message, key), (flow, message, key)
        assert acl_decision(acl, peer_cn, flow, message, key) == "allow", (flow, message, key)
    # ... and, over every message type, direction and a set of keys in and outside the
    # robot's namespace, the ACL allows what the spec allows and nothing else.
    for key in candidate_keys():
        for flow in FLOWS:
            for message in ACL_MESSAGES:
                want = "allow" if meant_to_allow(side, flow, message, key) else "deny"
                got = acl_decision(acl, peer_cn, flow, message, key)
                assert got == want, (flow, message, key)


@pytest.mark.parametrize("name", ["slave-tls", "master-tls"])
@pytest.mark.parametrize(
    "cert_cn", ["intruder", "twoport-{side}-paper_2dof"], ids=["stranger", "same-role"]
)
def test_acl_denies_everything_to_other_certificates(name: str, cert_cn: str) -> None:
    """A stranger, or a certificate of this host's own role, gets nothing."""
    side = side_of(name)
    acl = acl_of(name)
    cert_cn = cert_cn.format(side=side.value)
    for flow, message, key in twoport_traffic(side, Keys(ROBOT)):
        assert acl_decision(acl, cert_cn, flow, message, key) == "deny"


def test_acl_rules_mirror_each_other() -> None:
    """Same rule ids on both hosts, same messages and keys, ingress and egress swapped."""
    slave = {rule["id"]: rule for rule in acl_of("slave-tls")["rules"]}
    master = {rule["id"]: rule for rule in acl_of("master-tls")["rules"]}
    assert slave.keys() == master.keys()
    swap = {"ingress": "egress", "egress": "ingress"}
    for rule_id, rule in slave.items():
        other = master[rule_id]
        assert sorted(rule["messages"]) == sorted(other["messages"]), rule_id
        assert sorted(rule["key_exprs"]) == sorted(other["key_exprs"]), rule_id
        assert sorted(swap[f] for f in rule["flows"]) == sorted(other["flows"]), rule_id


# Certificates -------------------------------------------------------------------------------


def openssl(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["openssl", *args], capture_output=True, text=True, timeout=60)


def subject_cn(cert: Path) -> str:
    out = openssl("x509", "-in", str(cert), "-noout", "-subject", "-nameopt", "RFC2253").stdout
    match = re.search(r"CN=([^,\n]+)", out)
    assert match, out
    return match.group(1)


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed")
def test_make_certs_output_matches_the_tls_configs(tmp_path: Path) -> None:
    out = tmp_path / "tls"
    run = subprocess.run(
        ["bash", str(MAKE_CERTS), "--slave-ip", SLAVE_ADDRESS.split(":")[0], str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stderr
    for file in ("ca.crt", "ca.key", "slave.crt", "slave.key", "master.crt", "master.key"):
        assert (out / file).is_file(), file
        assert file in run.stdout, "make-certs.sh prints what it made"
    for key in ("ca.key", "slave.key", "master.key"):
        assert (out / key).stat().st_mode & 0o077 == 0, f"{key} must not be group/world readable"

    # Every certificate file a TLS config names is one make-certs.sh makes (never ca.key).
    for name in ("slave-tls", "master-tls"):
        tls = get(load(name), "transport/link/tls")
        assert isinstance(tls, dict)
        for value in tls.values():
            if isinstance(value, str) and value.startswith(TLS_DIR):
                assert (out / value.removeprefix(TLS_DIR)).is_file(), value
                assert not value.endswith("ca.key")

    # Common names are the ACL subjects of the other side.
    slave_cn, master_cn = subject_cn(out / "slave.crt"), subject_cn(out / "master.crt")
    assert [s["cert_common_names"] for s in acl_of("master-tls")["subjects"]] == [[slave_cn]]
    assert [s["cert_common_names"] for s in acl_of("slave-tls")["subjects"]] == [[master_cn]]

    # The slave's certificate is for the address the master dials; the chain verifies.
    (endpoint,) = get(load("master-tls"), "connect/endpoints")
    host = endpoint.removeprefix("tls/").rsplit(":", 1)[0]
    ca = str(out / "ca.crt")
    slave_ok = openssl(
        "verify", "-CAfile", ca, "-purpose", "sslserver", "-verify_ip", host, str(out / "slave.crt")
    )
    assert slave_ok.returncode == 0, slave_ok.stdout + slave_ok.stderr
    wrong_ip = openssl(
        "verify",
        "-CAfile",
        ca,
        "-purpose",
        "sslserver",
        "-verify_ip",
        "192.0.2.99",
        str(out / "slave.crt"),
    )
    assert wrong_ip.returncode != 0
    master_ok = openssl("verify", "-CAfile", ca, "-purpose", "sslclient", str(out / "master.crt"))
    assert master_ok.returncode == 0, master_ok.stdout + master_ok.stderr
    master_as_server = openssl(
        "verify", "-CAfile", ca, "-purpose", "sslserver", str(out / "master.crt")
    )
    assert master_as_server.returncode != 0, "the master certificate is for clients only"

    # A second run refuses to overwrite.
    before = (out / "ca.crt").read_bytes()
    again = subprocess.run(
        ["bash", str(MAKE_CERTS), str(out)], capture_output=True, text=True, timeout=60
    )
    assert again.returncode != 0 and "exists" in again.stderr
    assert (out / "ca.crt").read_bytes() == before


# Shell scripts ------------------------------------------------------------------------------

SCRIPTS = sorted(DEPLOY.rglob("*.sh"))


def test_the_scripts_are_there() -> None:
    assert {MAKE_CERTS, SETUP_CAN} <= set(SCRIPTS)


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_script_parses_and_is_strict(script: Path) -> None:
    run = subprocess.run(["bash", "-n", str(script)], capture_output=True, text=True, timeout=30)
    assert run.returncode == 0, run.stderr
    text = script.read_text(encoding="utf-8")
    assert text.startswith("#!/usr/bin/env bash\n")
    assert re.search(r"^set -euo pipefail$", text, re.M)
    assert os.access(script, os.X_OK), f"{script.name} should be executable"


def as_unprivileged(argv: list[str]) -> list[str]:
    """Run ``argv`` as nobody when the tests run as root (to show root is not needed)."""
    if os.geteuid() == 0 and shutil.which("setpriv"):
        return ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", *argv]
    return argv


@pytest.mark.parametrize("script", [SETUP_CAN, MAKE_CERTS], ids=lambda p: p.name)
def test_help_exits_zero_without_root(script: Path) -> None:
    # The script goes in on stdin, so nobody needs no access to the checkout.
    run = subprocess.run(
        as_unprivileged(["bash", "-s", "--", "--help"]),
        input=script.read_text(encoding="utf-8"),
        capture_output=True,
        text=True,
        timeout=30,
        cwd="/",
    )
    assert run.returncode == 0, run.stderr
    assert run.stdout.startswith("Usage:")
    if script == SETUP_CAN:
        assert "--vcan" in run.stdout
        assert "1000000" in run.stdout


def test_setup_can_runs_the_documented_commands() -> None:
    """The commands the brief fixes, in the script (not run here: it needs root and CAN)."""
    text = SETUP_CAN.read_text(encoding="utf-8")
    for fragment in (
        'run ip link set "$iface" down',
        'run ip link set "$iface" type can bitrate "$bitrate" restart-ms "$restart_ms"',
        'run ip link set "$iface" txqueuelen "$txqueuelen"',
        'run ip link set "$iface" up',
        "modprobe vcan",
        'run ip link add dev "$iface" type vcan',
        "EUID == 0",
    ):
        assert fragment in text, fragment
    assert text.index("--help) usage; exit 0") < text.index("EUID == 0")


# systemd units ------------------------------------------------------------------------------


def read_unit(path: Path) -> configparser.ConfigParser:
    parser = configparser.ConfigParser(strict=False, interpolation=None, delimiters=("=",))
    parser.optionxform = str  # type: ignore[assignment,method-assign]  # keys are case-sensitive
    parser.read(path, encoding="utf-8")
    return parser


def read_env(path: Path) -> dict[str, str]:
    env = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            key, _, value = line.partition("=")
            env[key.strip()] = " ".join(shlex.split(value))
    return env


@pytest.mark.parametrize("side", ["slave", "master"])
def test_unit_has_the_real_time_settings(side: str) -> None:
    unit = read_unit(SYSTEMD_DIR / f"twoport-{side}.service")
    service = unit["Service"]
    assert service["User"] == "twoport"
    assert service["Restart"] == "on-failure"
    assert service["KillSignal"] == "SIGTERM"
    assert service["TimeoutStopSec"] == "2"
    assert service["CPUSchedulingPolicy"] == "fifo"
    assert 1 <= int(service["CPUSchedulingPriority"]) <= 99
    assert 1 <= int(service["LimitRTPRIO"]) <= 99
    assert service["LimitMEMLOCK"] == "infinity"
    assert {int(cpu) for cpu in service["CPUAffinity"].split()}
    assert -20 <= int(service["Nice"]) <= 19
    assert service["EnvironmentFile"] == f"/etc/twoport/{side}.env"
    argv = shlex.split(service["ExecStart"])
    assert argv[:6] == [
        "/opt/twoport/venv/bin/python",
        "-m",
        side,
        "$TWOPORT_HAL",  # unbraced: systemd splits it into words
        "--zenoh-config",
        f"/etc/twoport/zenoh/{side}.json5",
    ]
    assert "$TWOPORT_ARGS" in argv[6:]
    assert config_path(side).is_file()
    assert unit["Install"]["WantedBy"] == "multi-user.target"
    text = (SYSTEMD_DIR / f"twoport-{side}.service").read_text(encoding="utf-8")
    assert re.search(r"^After=network-online\.target$", text, re.M)
    assert re.search(r"^Wants=network-online\.target$", text, re.M)


def twoport_args(side: str) -> dict[str, list[str]]:
    env = read_env(SYSTEMD_DIR / f"{side}.env")
    args = shlex.split(env["TWOPORT_ARGS"])
    parsed: dict[str, list[str]] = {}
    i = 0
    while i < len(args):
        flag = args[i]
        if flag in RT_FLAGS_SWITCH:
            parsed.setdefault(flag, []).append("")
            i += 1
        else:
            assert flag in RT_FLAGS_WITH_VALUE, f"unknown flag {flag} in {side}.env"
            assert i + 1 < len(args), f"{flag} needs a value"
            parsed.setdefault(flag, []).append(args[i + 1])
            i += 2
    return parsed


@pytest.mark.parametrize("side", ["slave", "master"])
def test_env_file_fits_its_unit(side: str) -> None:
    service = read_unit(SYSTEMD_DIR / f"twoport-{side}.service")["Service"]
    args = twoport_args(side)
    assert args["--robot"] == [ROBOT]
    (priority,) = (int(p) for p in args["--realtime-priority"])
    assert int(service["CPUSchedulingPriority"]) < priority <= int(service["LimitRTPRIO"])
    cpus = {int(c) for c in args["--cpu"]}
    assert cpus and cpus <= {int(c) for c in service["CPUAffinity"].split()}
    io_cpus = {int(c) for c in args.get("--io-cpu", [])}  # Zenoh's threads off the loop's CPU
    assert io_cpus <= {int(c) for c in service["CPUAffinity"].split()} and not io_cpus & cpus
    assert "--lock-memory" in args  # LimitMEMLOCK=infinity is there for it
    assert "--zenoh-config" not in args and "--hal" not in args  # ExecStart, TWOPORT_HAL
    env = read_env(SYSTEMD_DIR / f"{side}.env")
    assert env["TWOPORT_HAL"] == "--hal can --hardware /etc/twoport/hardware.toml"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze")
def test_units_pass_systemd_analyze(tmp_path: Path) -> None:
    """Unknown keys and unparsable values are reported as '<file>:<line>: ...'; the missing
    /opt/twoport install on this machine is the only complaint allowed. The drop-ins are
    installed beside the units as the guide names them (step 7), and loaded from there."""
    units = []
    for unit in SYSTEMD_DIR.glob("*.service"):
        shutil.copy(unit, tmp_path / unit.name)
        units.append(str(tmp_path / unit.name))
    assert len(units) >= 2
    for side in ("slave", "master"):
        dropin_dir = tmp_path / f"twoport-{side}.service.d"
        dropin_dir.mkdir()
        shutil.copy(SYSTEMD_DIR / "sim.conf", dropin_dir / "sim.conf")
        shutil.copy(SYSTEMD_DIR / f"{side}-tls.conf", dropin_dir / "tls.conf")
    run = subprocess.run(
        ["systemd-analyze", "verify", *units],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "SYSTEMD_UNIT_PATH": f"{tmp_path}:"},  # trailing ':' keeps the rest
    )
    complaints = [
        line
        for line in (run.stdout + run.stderr).splitlines()
        if line.startswith(str(tmp_path)) and "is not executable" not in line
    ]
    assert complaints == []


# All files ----------------------------------------------------------------------------------

DEPLOY_FILES = sorted(p for p in DEPLOY.rglob("*") if p.is_file())
IPV4 = re.compile(r"(?<![\w.])(\d{1,3}(?:\.\d{1,3}){3})(?![\w.])")
MACHINE_PATH = re.compile(r"(?<![\w.-])/(?:tmp|work|root)(?![\w-])")


@pytest.mark.parametrize("path", DEPLOY_FILES, ids=lambda p: str(p.relative_to(DEPLOY)))
def test_files_name_only_documentation_or_loopback_addresses(path: Path) -> None:
    text = path.read_text(encoding="utf-8")
    for address in IPV4.findall(text):
        ip = ipaddress.ip_address(address)
        assert ip in ipaddress.ip_network("192.0.2.0/24") or ip.is_loopback, address
    assert not MACHINE_PATH.search(text), MACHINE_PATH.search(text)


def test_readme_walks_through_two_machines() -> None:
    text = (DEPLOY / "README.md").read_text(encoding="utf-8")
    assert "## Running master and slave on two machines" in text
    for must in (
        "pip install",
        "7447",
        "python -m slave --hal sim --zenoh-config deploy/zenoh/slave.json5",
        "python -m master --hal sim --zenoh-config deploy/zenoh/master.json5",
        "make-certs.sh",
        "useradd",
        "systemctl daemon-reload",
        "enable --now",
        "PREEMPT_RT",
        "isolcpus",
        "nohz_full",
        "chrt -p",
        "cyclictest",
        "chrony",
        "ptp4l",
        "phc2sys",
        "bench/processes.py",
        "ping -c 1000 -i 0.001",
        "setup-can.sh",
        "candump can0",
        "does not do",
    ):
        assert must in text, must
    for ref in re.findall(r"deploy/[A-Za-z0-9_./-]*[A-Za-z0-9_]", text):
        assert (ROOT / ref).exists(), ref
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert blocks
    for block in blocks:
        compile(textwrap.dedent(block), "README.md", "exec")  # the snippets are valid Python
