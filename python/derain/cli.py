"""The `derain` command line: one subcommand per role, each defined beside the code it drives.

Each subcommand module exposes ``register(subparsers)`` that adds its parser and sets ``func``.
Modules are imported lazily by name so that ``derain data ...`` does not pay for importing torch.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# (subcommand, module that registers it, one-line help)
SUBCOMMANDS: list[tuple[str, str, str]] = [
    ("data", "derain.data.cli", "generate, inspect and preview recordings"),
    ("train", "derain.train", "train a deraining network (derain_net or prenet)"),
    ("train-steering", "derain.train_steering", "train PilotNet on clear frames"),
    ("export", "derain.export", "export a trained run to ONNX with its contract"),
    ("interpolate", "derain.interpolate", "blend a fine-tuned model with its base, weight by weight"),
    ("eval", "derain.evaluate", "evaluate an ONNX model on a split"),
    ("experiment", "derain.experiments.cli", "regenerate the paper's tables and figures"),
    ("video", "derain.video", "derain a dashcam video"),
]


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser with ``command``'s module registered (every module for None); the others are
    named with their help only, which is all ``derain --help`` shows: importing ``derain.train``
    imports torch, 2-4 s before ``derain data inspect`` could start."""
    parser = argparse.ArgumentParser(prog="derain", description=__doc__.splitlines()[0])
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name, help_text in SUBCOMMANDS:
        if command is None or name == command:
            importlib.import_module(module_name).register(subparsers, name=name, help=help_text)
        else:
            subparsers.add_parser(name, help=help_text)
    return parser


def chosen_command(argv: list[str]) -> str:
    """The subcommand ``argv`` names (its first word that is not an option), or "" for none."""
    return next((a for a in argv if not a.startswith("-")), "")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(chosen_command(argv))
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (FileNotFoundError, ValueError, RuntimeError, OSError, ArithmeticError) as exc:
        print(f"derain {args.command}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
