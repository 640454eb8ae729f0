"""Fabrication (paper Sec. III): how a foam hand is made from its model.

One idea per module:

- :mod:`~foamlab.fabrication.mould`: two-part moulds to 3D print (parting plane,
  registration keys, pour hole, vents, wrist channel; checked, exported as STL);
- :mod:`~foamlab.fabrication.foam`: how much foam to mix, and of each component;
- :mod:`~foamlab.fabrication.sizing`: servo and pulley sizing from the simulator, and the
  tendon force limit that results;
- :mod:`~foamlab.fabrication.sewing`: 1:1 sewing templates of the tendons' via points;
- :mod:`~foamlab.fabrication.bom`: the bill of materials;
- :mod:`~foamlab.fabrication.quality`: mesh quality and a mesh refinement study.

Command line (each writes its files and a JSON report into ``--out``)::

    foamlab fabricate mould  --hand four_finger --out DIR
    foamlab fabricate sizing --hand four_finger --out DIR
    foamlab fabricate bom    --hand four_finger --out DIR
    foamlab fabricate sewing --hand four_finger --out DIR
    foamlab fabricate refinement --out data/four_finger_refinement.json

Example
-------
>>> import foamlab.fabrication as fab
>>> sorted(fab.SERVOS)
['HS-311', 'XL430-W250', 'XM430-W350']
"""
from foamlab._util import require_extra

require_extra("fabrication", ["matplotlib", "manifold3d"])

from foamlab.fabrication.bom import BillOfMaterials, bill_of_materials
from foamlab.fabrication.foam import FLEXFOAM_IT_X, FoamMix, FoamProduct, foam_to_mix
from foamlab.fabrication.mould import DEFAULT_BED, Mould, MouldError, MouldPart, mould, undercut_area
from foamlab.fabrication.quality import quality_report, refinement_study
from foamlab.fabrication.sewing import SewingGuide, sewing_guide, tendon_fingers
from foamlab.fabrication.sizing import (SERVOS, Servo, ServoSizing, TendonDemands, force_limit_effect,
                                        limited_simulator, size_servo, sizing_table, tendon_demands)

__all__ = ["mould", "Mould", "MouldPart", "MouldError", "undercut_area", "DEFAULT_BED",
           "FoamProduct", "FoamMix", "foam_to_mix", "FLEXFOAM_IT_X",
           "Servo", "SERVOS", "TendonDemands", "ServoSizing", "tendon_demands", "size_servo", "sizing_table",
           "limited_simulator", "force_limit_effect",
           "sewing_guide", "SewingGuide", "tendon_fingers",
           "bill_of_materials", "BillOfMaterials", "quality_report", "refinement_study"]
