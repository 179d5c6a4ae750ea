"""jaxforce: grasp and regrasp planning under changing forceful operations, on batched JAX LPs.

Decisions are made in float64 by default: the public solver functions enable 64-bit types only
inside their own scope (``jax.enable_x64``), so a user's JAX code keeps its global setting. Pass
``dtype=jnp.float32`` to the solver functions for single precision.

Physics validation (MuJoCo) lives in :mod:`jaxforce.physics`, imported on demand.
"""

from .collisions import CollisionReport, CollisionScene, Table, collision_scene
from .contacts import ContactSet, contact_generators, outer_pyramid_mu, tangent_basis
from .grasps import Configurations, Grasps, Gripper, dual_arm_configurations, sample_grasps
from .kinematics import (
    Reachability,
    Robot,
    default_object_poses,
    default_robot,
    load_robot,
    reachability,
)
from .motions import MotionError, MotionPlanner, MotionSettings
from .cache import CacheWarning
from .objects import (
    MeshRepairWarning,
    Object,
    gravity_wrench,
    make_pose,
    repair_mesh,
    rotation_matrix,
)
from .operations import (
    Operations,
    circular_cut,
    cutting,
    drilling,
    line_cut,
    operation_wrenches,
    operations_on_face,
    puncturing,
)
from .planner import (
    PLAN_SCHEMA,
    InfeasibleTaskError,
    Plan,
    RegraspSequence,
    feasibility_tensor,
    greedy_sequence,
    min_regrasp_sequence,
    naive_sequence,
    plan_task,
)
from .refine import HoldPoses, RefinedGrasps, optimize_hold_pose, refine_grasps
from .solver import (
    SafetyFactorSolution,
    Status,
    certified_safety_factor,
    dual_bound,
    safety_factor,
    safety_factor_mixed,
    sharded_map,
    solve_safety_factor,
)
from .stability import StabilityResult, configuration_margins, gravity_margins
from .tasks import Task, check_operations, default_task, load_task
from .viewer import write_viewer

__version__ = "0.1.0"

__all__ = [
    "CacheWarning",
    "CollisionReport",
    "CollisionScene",
    "Configurations",
    "ContactSet",
    "Grasps",
    "HoldPoses",
    "Gripper",
    "InfeasibleTaskError",
    "MeshRepairWarning",
    "MotionError",
    "MotionPlanner",
    "MotionSettings",
    "Object",
    "Operations",
    "PLAN_SCHEMA",
    "Plan",
    "Reachability",
    "RefinedGrasps",
    "RegraspSequence",
    "Robot",
    "Table",
    "SafetyFactorSolution",
    "StabilityResult",
    "Status",
    "Task",
    "check_operations",
    "circular_cut",
    "collision_scene",
    "configuration_margins",
    "contact_generators",
    "cutting",
    "default_object_poses",
    "default_robot",
    "default_task",
    "drilling",
    "dual_arm_configurations",
    "feasibility_tensor",
    "gravity_margins",
    "gravity_wrench",
    "greedy_sequence",
    "line_cut",
    "load_robot",
    "load_task",
    "make_pose",
    "min_regrasp_sequence",
    "naive_sequence",
    "operation_wrenches",
    "operations_on_face",
    "optimize_hold_pose",
    "outer_pyramid_mu",
    "plan_task",
    "puncturing",
    "reachability",
    "refine_grasps",
    "repair_mesh",
    "rotation_matrix",
    "safety_factor",
    "safety_factor_mixed",
    "certified_safety_factor",
    "dual_bound",
    "sample_grasps",
    "sharded_map",
    "solve_safety_factor",
    "tangent_basis",
    "write_viewer",
]
