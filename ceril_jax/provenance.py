"""What trains a run: the package version and, from a git checkout, its commit and whether
tracked files differ from it, and the CPU (recorded in config.yaml and eval.json)."""

from __future__ import annotations

import functools
import hashlib
import platform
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
def cpu() -> str:
    """This machine's processor: vendor, family, model and name from /proc/cpuinfo (the
    machine name where there is none). XLA compiles for the host's CPU, so the same code
    rounds differently on another one: the same seed gives the same numbers only on the
    same CPU."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.processor() or platform.machine()
    fields = {}
    for line in lines:
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    parts = [fields.get(k, "") for k in ("vendor_id", "cpu family", "model", "model name")]
    return " / ".join(parts) if any(parts) else platform.machine()


@functools.cache
def trained_by() -> dict:
    """{"version", "commit", "dirty", "cpu"}: commit and dirty are None outside a git
    checkout (an installed copy); dirty is whether a tracked file differs from the commit;
    cpu is `cpu()`."""
    commit = _git("rev-parse", "HEAD") if (ROOT / ".git").exists() else None
    status = _git("status", "--porcelain", "--untracked-files=no") if commit else None
    return {"version": __version__, "commit": commit, "dirty": None if status is None else bool(status), "cpu": cpu()}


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
