"""Inverse kinematics: datasets, learners and their honest evaluation (chapter README: ``foamlab/ik/README.md``).

- :mod:`~foamlab.ik.datasets`: simulated datasets (activations -> fingertips)
- :mod:`~foamlab.ik.learners`: the learners of paper Fig. 9 (scikit-learn estimators)
- :mod:`~foamlab.ik.rl`: a goal-conditioned Gymnasium environment (DDPG + HER)
- :mod:`~foamlab.ik.evaluation`: re-simulated errors, learning curves, the comparison
  (its names are this package's: ``foamlab.ik.compare``, ``foamlab.ik.learning_curve``, ...)
- :mod:`~foamlab.ik.ordering`: why our Fig. 9 ranks the learners differently
"""
from foamlab._util import require_extra

require_extra("ik", ["sklearn", "gymnasium", "torch", "stable_baselines3", "matplotlib", "tqdm"])

from foamlab.ik.evaluation import *  # noqa: F401,F403
from foamlab.ik import datasets, evaluation, learners, ordering, rl
from foamlab.ik.evaluation import __all__ as _evaluation_all

__all__ = list(_evaluation_all) + ["datasets", "evaluation", "learners", "ordering", "rl"]
