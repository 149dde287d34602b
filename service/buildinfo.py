"""What build of the package is running: its version and, when known, its git revision
(written into recordings and checkpoints so a file says what made it)."""
from __future__ import annotations

import functools
import subprocess
from pathlib import Path

#: Written at packaging time by whoever builds without a git checkout at run time (e.g.
#: ``git rev-parse HEAD > service/REVISION`` before a container build); read when git cannot tell.
REVISION_FILE = Path(__file__).with_name("REVISION")


def package_version() -> str:
    try:
        from importlib.metadata import version

        return version("bearing-slam")
    except Exception:  # not installed (a source tree)
        return "unknown"


@functools.lru_cache(maxsize=1)
def git_revision() -> str:
    """The commit of the source tree this module runs from (``+dirty`` when tracked files
    differ from it); else the revision file written at install time; else ``unknown``.
    Never fails: git may be missing, the tree may not be a checkout."""
    here = Path(__file__).resolve().parent
    try:
        rev = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=5)
        if rev.returncode == 0 and rev.stdout.strip():
            dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                                   capture_output=True, text=True, timeout=10)
            return rev.stdout.strip() + ("+dirty" if dirty.returncode == 0 and dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        pass
    try:
        text = REVISION_FILE.read_text().strip()
        if text:
            return text
    except (OSError, UnicodeDecodeError):
        pass
    return "unknown"
