"""Where the data folders (tasks/, agents/, leaderboard/) live.

``setup.py`` installs the repository's top-level ``tasks/``, ``agents/`` and
``leaderboard/`` folders inside the package as ``residual_bench/_data/<name>``.
In a source checkout (tests run from the repo) the top-level folders are used.
"""

from __future__ import annotations

import pathlib

_PKG = pathlib.Path(__file__).resolve().parent


def data_dir(name):
    """Path of the ``tasks``, ``agents`` or ``leaderboard`` folder."""
    if name not in ("tasks", "agents", "leaderboard"):
        raise ValueError(f"unknown data folder {name!r}; allowed: tasks, agents, leaderboard")
    installed = _PKG / "_data" / name
    if installed.is_dir():
        return installed
    source = _PKG.parent / name
    if source.is_dir():
        return source
    raise FileNotFoundError(
        f"residual_bench data folder {name!r} not found (looked in {installed} and {source}); "
        "reinstall the package with `pip install .`")
