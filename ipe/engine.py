"""pybullet, imported once without its banner.

pybullet's C module prints its build time on stderr when it is imported: a line that every flow's
`error:` message and every Ray worker's log began with. The simulation and the renderer import it from
here; once imported, a plain `import pybullet` elsewhere is silent too.
"""
import os
import sys


def _quiet_import():
    sys.stderr.flush()  # what Python has buffered goes out before the descriptor is redirected
    try:
        saved = os.dup(2)
    except OSError:  # no stderr at all: nothing to keep clean
        import pybullet
        return pybullet
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 2)
        import pybullet
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(null)
    return pybullet


pb = _quiet_import()
