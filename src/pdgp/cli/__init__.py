"""The `pdgp` command line: argument parsing only; every sub-command is a composition of library calls.

Errors the user can fix (bad arguments, bad files) end with exit code 2 and one line on stderr;
`--debug` shows the traceback instead. Results that did not converge exit with code 1.

The package: :func:`main` here (the `pdgp` entry point, also ``python -m pdgp.cli``), the parser
(:mod:`~pdgp.cli.parser`, ``build_parser``), the commands (:mod:`~pdgp.cli.data_commands`: robot,
simulate, import; :mod:`~pdgp.cli.fit_commands`: fit, constrain; :mod:`~pdgp.cli.experiment_commands`:
evaluate, verify, control, reproduce) and their shared argument types and checks (:mod:`~pdgp.cli.args`).
Parsing imports neither JAX nor PyBullet: the commands import the library inside their functions.
"""

from __future__ import annotations

import os
import sys
import traceback

from pdgp.cli.args import _UsageError
from pdgp.cli.parser import build_parser

# XLA's C++ log (read when JAX loads, after parsing): its "Very slow compile? ... file a bug"
# banner and other log lines are not for a command's user; errors still raise. A value the
# user set is kept.
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    debug = "--debug" in argv
    from pdgp.errors import PdgpError

    try:
        args = build_parser().parse_args(argv)
        from pdgp import jax_cache

        jax_cache.enable()  # compiled programs persist across runs (PDGP_JAX_CACHE=off disables)
        return int(args.func(args) or 0)
    except _UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except (PdgpError, OSError) as exc:
        if debug:
            traceback.print_exc()
        message = " ".join(str(exc).split())
        print(f"pdgp: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("pdgp: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a bug, not a user error: say so in one line, keep the details for --debug
        if debug:
            traceback.print_exc()
        message = " ".join(f"{type(exc).__name__}: {exc}".split())
        print(f"pdgp: internal error (rerun with --debug for the traceback): {message}", file=sys.stderr)
        return 1
