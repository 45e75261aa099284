"""srf: rendering deformable surface reflectance fields."""

import os as _os

__version__ = "0.1.0"

# One Numba cache for every srf process (make demo, make test, the commands run by hand):
# $XDG_CACHE_HOME/srf/numba, else ~/.cache/srf/numba, unless NUMBA_CACHE_DIR is set. Without it
# Numba caches beside the sources, and a command run by hand after `make demo` compiled every
# kernel again (about 50 s). Set before Numba is imported (it reads the variable then).
if "NUMBA_CACHE_DIR" not in _os.environ:
    _dir = _os.path.join(_os.environ.get("XDG_CACHE_HOME") or _os.path.join(_os.path.expanduser("~"), ".cache"),
                         "srf", "numba")
    try:
        _os.makedirs(_dir, exist_ok=True)
        _os.environ["NUMBA_CACHE_DIR"] = _dir
    except OSError:  # an unwritable home: Numba's own default
        pass
