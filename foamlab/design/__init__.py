"""Design: the tendon design studio and the tools behind it (chapter README: ``foamlab/design/README.md``).

- :mod:`~foamlab.design.studio`: edit a routing by clicking on the hand
- :mod:`~foamlab.design.posing`: poke the foam, or find the tendons that reach a pose
- :mod:`~foamlab.design.workspace`: where a routing can take each fingertip
- :mod:`~foamlab.design.motions`: record, play back and export motions
- :mod:`~foamlab.design.routing_optimisation`: move via points so the hand reaches poses
"""
from foamlab._util import require_extra

require_extra("design", ["anywidget", "ipywidgets", "meshcat", "pandas", "tqdm"])

from foamlab.design import motions, posing, routing_optimisation, studio, workspace

__all__ = ["motions", "posing", "routing_optimisation", "studio", "workspace"]
