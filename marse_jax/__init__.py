"""marse-jax: differentiable simulation and gain tuning of the ETS-MARSE exoskeleton (and any serial arm).

Public names are re-exported here; the modules hold one topic each:
``params`` (the arm's parameter pytree), ``robots`` (robot files and MJCF chains), ``draws`` (plant draws as an affine family of a few scalars), ``dynamics`` (kinematics, M, C, G), ``plant``
(non-idealities and the integration step), ``mjcf`` (the MuJoCo model of the same arm),
``fractional`` (Grunwald-Letnikov operators), ``controllers`` (FPID, NFSMC, NCFPIDSMC and
baselines), ``references``, ``loop`` (the closed loop, two modes), ``backends`` (the plant's
implementations as values: native XLA, C++ ffi, Pallas, MJX),
``metrics``, ``mjx_plant`` (MuJoCo MJX as the plant), ``sharding`` (batches over local devices),
``mc`` (the ``marse-mc`` Monte-Carlo CLI). Gain tuning is in the ``tuning`` package.
"""
from . import backends as backends
from .dynamics import bias_forces as bias_forces
from .dynamics import forward_dynamics as forward_dynamics
from .dynamics import forward_kinematics as forward_kinematics
from .dynamics import gravity_torques as gravity_torques
from .dynamics import ik_velocity as ik_velocity
from .dynamics import inverse_dynamics as inverse_dynamics
from .dynamics import jacobian as jacobian
from .dynamics import kinetic_energy as kinetic_energy
from .dynamics import mass_matrix as mass_matrix
from .dynamics import potential_energy as potential_energy
from .mjcf import to_mjcf as to_mjcf
from .params import ArmParams as ArmParams
from .params import add_human_arm as add_human_arm
from .params import etsmarse_params as etsmarse_params
from .params import ideal as ideal
from .params import scale_params as scale_params
from .params import validate_params as validate_params
from .plant import acceleration as acceleration
from .plant import backlash as backlash
from .plant import disturbance as disturbance
from .plant import joint_friction as joint_friction
from .plant import saturate as saturate
from .plant import step as step
from .controllers import CONTROLLERS as CONTROLLERS
from .controllers import ControlOptions as ControlOptions
from .controllers import Gains as Gains
from .controllers import get_controller as get_controller
from .controllers import make_gains as make_gains
from .controllers import paper_gains as paper_gains
from .controllers import validate_gains as validate_gains
from .dynamics import dynamics_terms as dynamics_terms
from .metrics import compute_metrics as compute_metrics
from .loop import LoopConfig as LoopConfig
from .loop import Trajectory as Trajectory
from .loop import rollout as rollout
from . import draws as draws
from . import robots as robots
from .params import n_joints as n_joints
