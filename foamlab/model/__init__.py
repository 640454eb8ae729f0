"""The model: what a foam hand is, before anything is solved (chapter README: ``foamlab/model/README.md``).

- :mod:`~foamlab.model.material`: foam parameters (paper Table I) and their Lame constants
- :mod:`~foamlab.model.hand`: :class:`Hand`, the tet mesh with pins, tendons and fingertips
- :mod:`~foamlab.model.routing`: tendon routings as designs (via points on the skin)
- :mod:`~foamlab.model.embedding`: tendon points bound into the mesh (what the simulator reads)
- :mod:`~foamlab.model.activations`: :func:`~foamlab.model.activations.check_activations`, the one
  rule for normalised activations (numbers in [0, 1], one per tendon) and its message
- :mod:`~foamlab.model.anatomy`: finger frames (where a finger points, its palm side)
- :mod:`~foamlab.model.keyframes`: tendon keyframes, the open-loop motions the studio records
  and the bench plays (paper Fig. 3)
"""
from foamlab.model.material import Material
from foamlab.model.hand import Hand
from foamlab.model import activations, anatomy, embedding, keyframes, routing

__all__ = ["Material", "Hand", "activations", "anatomy", "embedding", "keyframes", "routing"]
