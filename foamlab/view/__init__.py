"""The 3D view (chapter README: ``foamlab/view/README.md``).

- :mod:`~foamlab.view.handview`: the widget (meshcat's viewer in an anywidget) and its JS
- :mod:`~foamlab.view.scene`: :class:`~foamlab.view.scene.HandScene`, a hand drawn in it
- :mod:`~foamlab.view.live`: sliders that solve as they move, with a status line
"""
from foamlab._util import require_extra

require_extra("view", ["anywidget", "traitlets", "ipywidgets", "meshcat"])

from foamlab.view import handview, live, scene

__all__ = ["handview", "live", "scene"]
