"""The code that trains a run: the package version and, from a git checkout, its commit
and whether tracked files differ from it (recorded in config.yaml and eval.json)."""

from __future__ import annotations

import functools
import hashlib
import subprocess
from pathlib import Path

from ceril_jax import __version__

ROOT = Path(__file__).resolve().parent.parent  # the checkout, for an editable install


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


@functools.cache
def code_version() -> dict:
    """{"version", "commit", "dirty"}: commit and dirty are None outside a git checkout
    (an installed copy); dirty is whether a tracked file differs from the commit."""
    commit = _git("rev-parse", "HEAD") if (ROOT / ".git").exists() else None
    status = _git("status", "--porcelain", "--untracked-files=no") if commit else None
    return {"version": __version__, "commit": commit, "dirty": None if status is None else bool(status)}


# The package's modules that only report runs: a change to them changes no run's numbers.
REPORTING = ("table.py", "plots.py", "stats.py", "fingerprint.py")


def training_code_digest() -> str:
    """A digest of the package's training code: every module's path and bytes, less the
    reporting ones (`REPORTING`). An installed copy has one too (no git needed)."""
    root = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        name = path.relative_to(root).as_posix()
        if name not in REPORTING:
            digest.update(name.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()[:16]
