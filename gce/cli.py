"""The ``gce`` command line: parse, hand over to the library, map errors to exit codes.

Each verb lives in its own module exposing ``add_arguments(parser)`` and ``run(args) -> int``;
a verb's module is imported only when that verb runs, so ``gce --help`` stays fast.

Exit codes: 0 success; 2 a user error (bad recipe, bad input file, unknown name, a full or
read-only disk: the message says what, where and how to fix it, with no traceback unless
``--debug``); 1 an internal error (a bug: the traceback is printed); 130 interrupted
(``gce fit``: 130 on SIGINT, 143 on SIGTERM, resumable with ``--resume``); 141 the reader of
the output went away (a closed pipe). :func:`input_error_message` is the last line of
defence for exceptions of torch, numpy or Lightning that the input caused (see
docs/robustness.md, "Input errors").

Tests and notebooks call :func:`main` in-process: ``gce.cli.main(["plugins"])``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import errno
import importlib
import os
import sys
import traceback
from collections.abc import Sequence
from pathlib import Path

from gce import __version__
from gce.errors import UserError


@dataclasses.dataclass(frozen=True)
class Verb:
    """A CLI verb: where its implementation lives and its one-line help."""

    module: str
    help: str
    add: str = "add_arguments"
    run: str = "run"


VERBS: dict[str, Verb] = {
    "bench": Verb("gce.commands.bench", "speed, memory and FLOPs of the pose network"),
    "compare": Verb("gce.commands.compare", "one table of test metrics across runs or a sweep"),
    "config": Verb("gce.commands.config", "validate a recipe and print it fully resolved"),
    "evaluate": Verb(
        "gce.commands.evaluate", "score standard result pickles with the NOCS / HouseCat6D protocol"
    ),
    "export": Verb("gce.commands.export", "write a self-contained model file from a pose run"),
    "fit": Verb("gce.commands.fit", "run a recipe's stages, reusing finished artifacts"),
    "import-agpose": Verb(
        "gce.commands.import_agpose", "convert an official AG-Pose checkpoint into a gce network"
    ),
    "test": Verb("gce.commands.test", "test a trained pose stage: result pickles + tables"),
    "validate": Verb(
        "gce.commands.test", "run a trained pose stage on the validation split", run="run_validate"
    ),
    "plugins": Verb("gce.commands.plugins", "list registered encoders, fusions, priors, datasets"),
    "predict": Verb("gce.commands.predict", "poses and overlays for your own RGB-D frames"),
    "prototypes": Verb("gce.commands.prototypes", "build the semantic prototypes c_sem"),
    "sweep": Verb("gce.commands.sweep", "run a grid of overrides x seeds, one process per point"),
}
"""Top-level verbs."""

SUBVERBS: dict[str, tuple[str, dict[str, Verb]]] = {
    "data": (
        "generate, check and inspect datasets",
        {
            "synth": Verb("gce.commands.synthcat", "generate SynthCat in the HouseCat6D layout"),
            "check": Verb(
                "gce.commands.data", "validate a dataset layout", "add_check_arguments", "run_check"
            ),
            "show": Verb(
                "gce.commands.data", "draw GT boxes on a frame", "add_show_arguments", "run_show"
            ),
            "stats": Verb(
                "gce.commands.data",
                "instances and frames per category and split",
                "add_stats_arguments",
                "run_stats",
            ),
        },
    ),
}
"""Verbs with sub-verbs (``gce data synth ...``)."""


def _overview() -> str:
    lines = [
        f"gce {__version__}: GCE-Pose category-level pose and size estimation",
        "",
        "usage: gce [--version] [--debug] <verb> [arguments]",
        "",
        "verbs:",
    ]
    for name, verb in sorted(VERBS.items()):
        lines.append(f"  {name:<14} {verb.help}")
    for name, (text, subverbs) in sorted(SUBVERBS.items()):
        lines.append(f"  {name:<14} {text}: {', '.join(subverbs)}")
    lines += ["", "`gce <verb> --help` describes a verb's arguments."]
    return "\n".join(lines) + "\n"


def _run_verb(prog: str, verb: Verb, argv: list[str]) -> int:
    module = importlib.import_module(verb.module)
    parser = argparse.ArgumentParser(prog=prog, description=verb.help)
    parser.add_argument("--debug", action="store_true", help="show tracebacks of user errors")
    getattr(module, verb.add)(parser)
    args = parser.parse_intermixed_args(argv)  # options may follow the key=value overrides
    return int(getattr(module, verb.run)(args) or 0)


def _dispatch(argv: list[str]) -> int:
    if not argv or argv[0] in {"-h", "--help", "help"}:
        sys.stdout.write(_overview())
        return 0
    if argv[0] == "--version":
        sys.stdout.write(f"gce {__version__}\n")
        return 0
    name, rest = argv[0], argv[1:]
    if name in VERBS:
        return _run_verb(f"gce {name}", VERBS[name], rest)
    if name in SUBVERBS:
        text, subverbs = SUBVERBS[name]
        if not rest or rest[0] in {"-h", "--help"}:
            listing = "\n".join(f"  {n:<8} {v.help}" for n, v in subverbs.items())
            usage = f"usage: gce {name} <{'|'.join(subverbs)}> ..."
            sys.stdout.write(f"{usage}\n\n{text}:\n{listing}\n")
            return 0 if rest else 2
        if rest[0] in subverbs:
            return _run_verb(f"gce {name} {rest[0]}", subverbs[rest[0]], rest[1:])
        raise UserError(_unknown(f"{name} {rest[0]}", [f"{name} {s}" for s in subverbs]))
    raise UserError(_unknown(name, [*VERBS, *SUBVERBS]))


def _unknown(name: str, choices: Sequence[str]) -> str:
    from gce.registry import nearest

    suggestion = nearest(name, choices)
    hint = f" Did you mean 'gce {suggestion}'?" if suggestion else ""
    return f"unknown verb 'gce {name}'.{hint} `gce --help` lists the verbs."


_DEBUG_HINT = " (`gce --debug ...` shows where it was raised.)"

_ENVIRONMENT_ERRNOS = frozenset(
    code
    for code in (errno.ENOSPC, errno.EROFS, getattr(errno, "EDQUOT", None), errno.EMFILE)
    if code is not None
)


def user_message(error: UserError) -> str:
    """The message of a user error, without the traceback text a DataLoader worker adds.

    torch re-raises an exception from a worker process as the same type whose message is
    "Caught X in DataLoader worker process N. Original Traceback ...": the user needs only the
    original message, its last line(s).
    """
    text = str(error)
    if "Original Traceback" not in text:
        return text
    marker = f"{type(error).__name__}: "
    return text[text.rindex(marker) + len(marker) :].strip() if marker in text else text


def _user_paths(argv: Sequence[str]) -> list[Path]:
    """Every path the command line names (arguments, ``--opt=value``, ``key=value`` values)."""
    paths = []
    for item in argv:
        for candidate in (item, item.partition("=")[2]):
            if (
                candidate
                and not candidate.startswith("-")
                and ("/" in candidate or "." in candidate)
            ):
                paths.append(Path(candidate).absolute())
    return paths


def _within(path: Path, roots: Sequence[Path]) -> bool:
    """Whether ``path`` is one of ``roots``, inside one, or a folder on the way to one."""
    return any(
        path.is_relative_to(root) or (root.is_relative_to(path) and path.parent != path)
        for root in roots
    )


def input_error_message(error: BaseException, argv: Sequence[str]) -> str | None:
    """Say what is wrong when an exception from torch, numpy or Lightning comes from the input.

    The last line of defence: inputs are checked where they are read (and raise
    :class:`~gce.errors.UserError` there); this classifies what slipped through by what was
    raised and where: a :class:`UserError` a library re-raised as its cause, an
    ``OSError`` on a path the command line names or one the environment causes (a full or
    read-only disk), text that is not UTF-8, and memory exhaustion. Anything else is a bug.

    Returns:
        One paragraph, or None when the exception is an internal error.
    """
    seen: set[int] = set()
    link: BaseException | None = error
    while link is not None and id(link) not in seen:  # `raise X from user_error` in a library
        seen.add(id(link))
        if isinstance(link, UserError):
            return user_message(link)
        link = link.__cause__
    if isinstance(error, OSError) and error.errno is not None:
        filename = Path(error.filename).absolute() if error.filename else None
        reason = error.strerror or str(error)
        if error.errno in _ENVIRONMENT_ERRNOS:
            where = f" writing {filename}" if filename else ""
            return (
                f"{reason}{where}: the machine, not the input, stopped this run. Free space, "
                "raise the limit, or point the output (--out, paths.runs) at another disk."
            )
        if filename is not None and _within(filename, _user_paths(argv)):
            return (
                f"{filename}: {reason}. It is a path given on the command line or inside one: "
                "check that it exists, is the kind of file or folder the option expects, and "
                "that you may read (and, for outputs, write) it."
            )
    if isinstance(error, UnicodeDecodeError):
        return (
            f"an input file is not UTF-8 text ({error.reason} at byte {error.start}). Save text "
            "inputs (recipes, meta.txt, intrinsics) as UTF-8, or check that the path names the "
            "file you meant."
        )
    if isinstance(error, MemoryError) or type(error).__name__ == "OutOfMemoryError":
        first = str(error).splitlines()[0] if str(error) else "no detail"
        return (
            f"out of memory ({type(error).__name__}: {first}). "
            "Lower data.batch_size, data.eval_batch_size or data.num_points, or run on a device "
            "with more memory."
        )
    return None


def _print_error(message: str) -> None:
    sys.stderr.write(f"error: {message}\n")


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``gce`` command line and return its exit code (never raises).

    Args:
        argv: Arguments without the program name (default: ``sys.argv[1:]``).
    """
    args = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in args
    if debug and args and args[0] == "--debug":
        args = args[1:]
    try:
        return _dispatch(args)
    except UserError as error:
        if debug:
            traceback.print_exc()
        _print_error(user_message(error))
        return 2
    except SystemExit as exit_:  # argparse: --help (0) or a usage error (2)
        return exit_.code if isinstance(exit_.code, int) else (0 if exit_.code is None else 2)
    except KeyboardInterrupt:
        _print_error("interrupted.")
        return 130
    except BrokenPipeError:  # `gce config r.yaml | head`: the reader left, nothing to report
        with contextlib.suppress(OSError):
            sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - flushed at exit, never read
        return 141
    except Exception as error:
        message = input_error_message(error, args)
        if message is not None:
            if debug:
                traceback.print_exc()
            _print_error(message + _DEBUG_HINT)
            return 2
        traceback.print_exc()
        _print_error(
            "internal error (a bug in gce or a plugin, not in your input). Please report it "
            "with the traceback above (`gce --debug ...` also shows the tracebacks of input "
            "errors)."
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
