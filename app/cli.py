"""The `airloc` command. Thin: each group's subcommands live beside the code they drive."""

from __future__ import annotations

import argparse
import importlib
import sys

# (module, has `register(subparsers)`), in the order shown by --help.
GROUPS = [
    "model.data.commands",
    "model.train.commands",
    "model.eval.commands",
    "model.agents.commands",
    "app.commands",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="airloc",
        description="AiRLoc: aerial view image-goal localization - data, agents, evaluation and the human study.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in GROUPS:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name == name:
                continue   # group not built yet
            raise
        mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from model.data.dataset import DatasetError
    from model.data.prepare import ImportFailed

    try:
        return int(args.func(args) or 0)
    except (ImportFailed, DatasetError, FileExistsError, FileNotFoundError, ValueError) as e:
        print(f"airloc: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except Exception as e:      # a database that cannot be written or opened: one line, not a traceback
        from app.schema import SchemaError
        from app.storage import storage_problem

        if isinstance(e, SchemaError):      # a database newer than this code, or not airloc's
            print(f"airloc: error: {e}", file=sys.stderr)
            return 2

        problem = storage_problem(e) if type(e).__module__.startswith("sqlalchemy") else None
        if problem is None:
            raise
        print(f"airloc: error: {problem.log_line}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
