"""pybullet, imported once without its banner.

pybullet's C module prints its build time on stderr when it is imported: a line that every flow's
`error:` message and every Ray worker's log began with. The simulation and the renderer import it from
here; once imported, a plain `import pybullet` elsewhere is silent too.
"""
import os
import sys


def _quiet_import():
    if sys.stderr is not None:  # None under pythonw and some service launchers
        sys.stderr.flush()  # what Python has buffered goes out before the descriptor is redirected
    try:
        saved = os.dup(2)
    except OSError:  # no descriptor 2 at all: nothing to keep clean
        saved = None
    null = None
    try:
        if saved is not None:
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, 2)
        import pybullet
    finally:
        if saved is not None:
            os.dup2(saved, 2)
            os.close(saved)
        if null is not None:
            os.close(null)
    return pybullet


pb = _quiet_import()
