"""numba's on-disk cache for piezod's kernels, keyed by every piezod source file.

numba checks a cached kernel against its own source file only. Its documentation ("Notes on
caching", numba.readthedocs.io) says changes in other files, such as the functions a cached
function calls, do not invalidate the cache. piezod's compiled tick calls kernels in other
modules: the twin, the laws, the ring. So an edited law (``piezod/control/fl.py``), or an upgrade
that leaves ``piezod/runtime/tickkernels.py`` as it was, would run the old machine code in the
servo loop while the Python path runs the new one. This was seen on 2026-12-24: an edited
``twin.py`` kept its old code in the compiled tick until the cache files were deleted.

``configure`` runs when piezod is imported, before any kernel is compiled. It points numba's
cache at a directory named by a hash of the contents of every ``.py`` file of the piezod
package, so any change to any of them starts a new cache:

* the directory is ``piezod/__pycache__/numba-<hash>``, where numba's own in-tree cache would
  be (same permissions as before);
* a ``NUMBA_CACHE_DIR`` set by the user gets a ``piezod-<hash>`` subdirectory instead;
* set ``PIEZOD_NUMBA_CACHE=off`` to leave numba's cache as numba configures it.

The variable is set in the environment, so the loop and worker processes piezod starts use the
same cache. Old directories are not deleted: a running daemon may still use one
(``make clean`` removes them). Hashing the ~140 files takes a few ms when piezod is imported.
"""

from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path

_ROOT = Path(__file__).resolve().parent


def source_hash(root: Path = _ROOT) -> str:
    """A hash of the relative path and contents of every .py file under root (16 hex digits)."""
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode())
        h.update(b"\0")
        h.update(path.read_bytes())
        h.update(b"\0")
    return h.hexdigest()[:16]


def cache_dir(environ: dict[str, str] | os._Environ[str], root: Path = _ROOT) -> str | None:
    """The cache directory for piezod's kernels under ``environ`` (None: leave numba's as it is)."""
    if environ.get("PIEZOD_NUMBA_CACHE", "").lower() == "off":
        return None
    digest = source_hash(root)
    default = root / "__pycache__" / f"numba-{digest}"
    given = environ.get("NUMBA_CACHE_DIR", "")
    if not given:
        return str(default)
    p = Path(given)
    if p.name in (f"numba-{digest}", f"piezod-{digest}"):  # set by a piezod process that started this one
        return given
    if p.name.startswith("numba-") and p.parent.name == "__pycache__":  # … from other sources: ours instead
        return str(default)
    if p.name.startswith("piezod-"):  # a user's directory, set for other sources
        p = p.parent
    return str(p / f"piezod-{digest}")


def configure() -> None:
    """Point numba's cache at ``cache_dir(os.environ)``: in the environment, and in numba's
    config if numba is already imported (then it reads the environment no more)."""
    path = cache_dir(os.environ)
    if path is None:
        return
    os.environ["NUMBA_CACHE_DIR"] = path
    numba_config = sys.modules.get("numba.core.config")
    if numba_config is not None:
        numba_config.CACHE_DIR = path  # type: ignore[attr-defined]
