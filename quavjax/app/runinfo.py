"""Metadata of a run: versions, git revision, host, config choices (for the report)."""

from __future__ import annotations

import datetime as _dt
import os
import platform
import sys

from .._meta import git_revision, versions  # noqa: F401  (part of this module's interface)


def host() -> dict:
    return {
        "hostname": platform.node(),
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
        "argv": list(sys.argv),
        "started_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }
