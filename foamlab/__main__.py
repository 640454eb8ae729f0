"""``python -m foamlab``: the ``foamlab`` command (:mod:`foamlab.cli`)."""
import sys

from foamlab.cli import main

if __name__ == "__main__":
    sys.exit(main())
