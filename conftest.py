"""Test-suite settings shared by the unit tests and the notebooks run by nbval."""
import os

# Notebooks check this switch and shrink their heavy cells; nbval kernels inherit it.
os.environ.setdefault("FOAMLAB_QUICK", "1")
os.environ.setdefault("MPLBACKEND", "Agg")
