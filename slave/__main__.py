"""``python -m slave --hal sim|can``: the slave process (MBFC, supervisor, 1 kHz over Zenoh)."""

from __future__ import annotations

from common.process import run
from slave.node import SlaveNode


def add_arguments(parser) -> None:
    parser.add_argument("--environment", default="aluminum",
                        help="--hal sim: environment preset (default: %(default)s)")
    parser.add_argument("--seed", type=int, help="--hal sim: seed of the sensor noise")


def hal_arguments(args) -> dict:
    if args.hal == "sim":
        return {"environment": args.environment, "seed": args.seed}
    return {}


def main(argv: list[str] | None = None) -> int:
    return run("slave", SlaveNode, argv, add_arguments, hal_arguments)


if __name__ == "__main__":
    raise SystemExit(main())
