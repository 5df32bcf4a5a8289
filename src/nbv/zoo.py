"""rl-zoo3's scripts with nbv's env registered: ``python -m nbv.zoo SCRIPT ARGS...``.

rl-zoo3's ``train`` and ``enjoy`` import the env's package with ``--gym-packages nbv.env``;
``record_video`` has no such option and cannot find ``nbv/NextBestView-v0``. This imports
:mod:`nbv.env` (which registers the id) and then runs ``rl_zoo3.<SCRIPT>`` as its own command
line would, with the same arguments (docs/ENV.md). Needs ``pip install -e ".[zoo]"``.
"""

from __future__ import annotations

import runpy
import sys
from collections.abc import Sequence

SCRIPTS = ("train", "enjoy", "record_video")


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] not in SCRIPTS:
        print(
            f"usage: python -m nbv.zoo {{{','.join(SCRIPTS)}}} ARGS... (rl-zoo3's own "
            "arguments, with nbv/NextBestView-v0 registered)",
            file=sys.stderr,
        )
        return 2
    try:
        import rl_zoo3  # noqa: F401
    except ImportError:
        print('nbv.zoo: rl-zoo3 is not installed: pip install -e ".[zoo]"', file=sys.stderr)
        return 2
    import nbv.env  # noqa: F401 - registers nbv/NextBestView-v0

    script = args.pop(0)
    sys.argv = [f"rl_zoo3.{script}", *args]
    runpy.run_module(f"rl_zoo3.{script}", run_name="__main__", alter_sys=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
