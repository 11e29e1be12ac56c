"""What every command does with a user's mistake: one ``error: ...`` line, exit status 2.

A bad flag or config value (:class:`jaxtog.configs.ConfigError`), an unreadable or wrong
dataset file (:class:`jaxtog.data.io.DatasetError`), a broken workdir
(:class:`jaxtog.workdir.WorkdirError`) or a missing file is the user's to fix, so it is
reported as one line naming the file or the setting, never as a traceback::

    def main(argv=None) -> int:
        args = parse_args(argv)
        return run_main(run, args)
"""
from __future__ import annotations

import sys
from typing import Any, Callable

from jaxtog import workdir as workdirs
from jaxtog.configs import ConfigError
from jaxtog.data.io import DatasetError

USER_ERRORS: tuple[type[BaseException], ...] = (ConfigError, DatasetError, workdirs.WorkdirError,
                                                FileNotFoundError)


def report_user_error(error: BaseException) -> int:
    """Print ``error: ...`` to stderr; the exit status of a user error (2)."""
    print(f"error: {error}", file=sys.stderr)
    return 2


def run_main(fn: Callable[..., Any], *args: Any, errors: tuple[type[BaseException], ...] = USER_ERRORS) -> int:
    """``fn(*args)``; 0 when it returns, 2 (and one line) when it raises one of ``errors``."""
    try:
        fn(*args)
    except errors as e:
        return report_user_error(e)
    return 0
