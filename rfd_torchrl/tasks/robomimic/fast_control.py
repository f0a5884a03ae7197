"""Exact fast paths for robosuite's control loop: the same arithmetic, less Python per physics substep.

robosuite 1.5 runs its operational-space controller (OSC) in Python at every one of the 25
physics substeps of a control step, and that Python, not MuJoCo, is most of a control
step's time (about 80% of it, ``docs/robomimic.md``, "Where the time goes"). A small part
of that recomputes constants or repeats work within one substep (together 5-10% of a step):

* ``Robot.action_dim`` concatenates the controllers' limit arrays on every call, and the
  substep asks for it three times (two assertions and the action's slice);
* every site lookup formats the site's name and searches it (``site_name2id``);
* the reference site's Jacobians are computed three times per substep (for ``J_pos``,
  then again inside ``get_site_xvelp`` and ``get_site_xvelr``), and the part's base site's
  twice more for its velocities.

:func:`accelerate` swaps, on one robosuite env's robots and controllers, subclasses that
cache the constants (limits, site ids) and compute each site's two Jacobians once per
substep with one ``mj_jacSite`` call. Every array they hand on is computed by the same
MuJoCo and NumPy operations on the same inputs, so a simulation is the same to the bit
(``tests/test_robosuite_speed.py`` compares whole episodes). It applies only to the classes
it knows (fixed-base robots, robosuite's composite controllers, the OSC arm controller with
one reference site) and leaves anything else as it is. robosuite rebuilds its robots and
controllers at every hard reset, so :class:`~rfd_torchrl.tasks.robomimic.env.RobosuiteEnv`
calls :func:`accelerate` after each reset (``fast_control=True``, its default).

Example:
    >>> from rfd_torchrl.tasks.robomimic.env import make_robosuite
    >>> env = make_robosuite("Lift")
    >>> _ = env.reset()
    >>> accelerate(env), accelerate(env)          # applied once; a second call finds it applied
    (True, False)
"""
from __future__ import annotations

import numpy as np

__all__ = ["accelerate", "is_accelerated", "share_compiled_models"]

_FAST: dict[type, type] = {}


def _fast_class(base: type, methods: dict) -> type:
    """The cached subclass of ``base`` with ``methods`` (one per base class)."""
    if base not in _FAST:
        _FAST[base] = type(f"Fast{base.__name__}", (base,), {"_rfd_fast": True, **methods})
    return _FAST[base]


def _cached(owner: object, name: str, compute):
    """``owner.__dict__[name]``, computed once by ``compute()``."""
    value = owner.__dict__.get(name)
    if value is None:
        value = owner.__dict__[name] = compute()
    return value


# ----------------------------------------------------------------------------- robots
def _robot_methods(base: type) -> dict:
    def action_dim(self):
        return _cached(self, "_rfd_action_dim", lambda: base.action_dim.fget(self))

    return {"action_dim": property(action_dim, doc="Action space dimension (cached: the limits are constant).")}


# ----------------------------------------------------------------------------- composite controllers
def _composite_methods(base: type) -> dict:
    def action_limits(self):
        return _cached(self, "_rfd_action_limits", lambda: base.action_limits.fget(self))

    def get_controller_base_pose(self, controller_name):
        ids = _cached(self, "_rfd_base_site_ids", dict)
        sid = ids.get(controller_name)
        if sid is None:
            part = self.part_controllers[controller_name]
            sid = ids[controller_name] = self.sim.model.site_name2id(f"{part.naming_prefix}{part.part_name}_center")
        return np.array(self.sim.data.site_xpos[sid]), np.array(self.sim.data.site_xmat[sid].reshape([3, 3]))

    return {"action_limits": property(action_limits, doc="The parts' action limits (cached: constant)."),
            "get_controller_base_pose": get_controller_base_pose}


# ----------------------------------------------------------------------------- the OSC arm controller
class _SiteJacobians:
    """One substep's Jacobians of a site, computed once (``mj_jacSite`` gives both in one call)."""

    def __init__(self, data, site_id: int):
        import mujoco

        nv = data.model.nv
        self.jacp, self.jacr = np.zeros((3, nv)), np.zeros((3, nv))
        mujoco.mj_jacSite(data.model._model, data._data, self.jacp, self.jacr, site_id)


class _CachingData:
    """``sim.data`` for one controller call: the site Jacobian queries are answered once per site.

    Forwards everything else to robosuite's ``MjData`` binding. ``get_site_jacp``,
    ``get_site_jacr``, ``get_site_xvelp`` and ``get_site_xvelr`` return what the binding
    returns (new arrays, the velocities ``J @ qvel``), from Jacobians computed once per site.
    """

    def __init__(self, data, site_ids: dict):
        self._data_binding, self._site_ids, self._jac = data, site_ids, {}

    def __getattr__(self, name):
        return getattr(self._data_binding, name)

    def _jacobians(self, name: str) -> _SiteJacobians:
        jac = self._jac.get(name)
        if jac is None:
            sid = self._site_ids.get(name)
            if sid is None:
                sid = self._site_ids[name] = self._data_binding.model.site_name2id(name)
            jac = self._jac[name] = _SiteJacobians(self._data_binding, sid)
        return jac

    def get_site_jacp(self, name):
        return self._jacobians(name).jacp.copy()

    def get_site_jacr(self, name):
        return self._jacobians(name).jacr.copy()

    def get_site_xvelp(self, name):
        return np.dot(self._jacobians(name).jacp, self._data_binding.qvel)

    def get_site_xvelr(self, name):
        return np.dot(self._jacobians(name).jacr, self._data_binding.qvel)


class _CachingSim:
    """``sim`` for one controller call, whose ``data`` is a :class:`_CachingData`."""

    def __init__(self, sim, site_ids: dict):
        self._sim, self.data = sim, _CachingData(sim.data, site_ids)

    def __getattr__(self, name):
        return getattr(self._sim, name)


def _osc_methods(base: type) -> dict:
    def run_controller(self):
        # One substep's controller call: the state does not change inside it, so each site's Jacobians
        # are computed once and shared by J_pos/J_ori and the site velocities.
        real = self.sim
        self.sim = _CachingSim(real, _cached(self, "_rfd_site_ids", dict))
        try:
            return base.run_controller(self)
        finally:
            self.sim = real

    return {"run_controller": run_controller}


# ----------------------------------------------------------------------------- compiled models
_MODELS: dict[str, object] = {}  # processed XML -> the MjModel MuJoCo compiled from it (the latest few)
_MODELS_KEPT = 2


def _compile(xml: str):
    """MuJoCo's compile of a model's XML (the step :func:`share_compiled_models` saves)."""
    import mujoco

    return mujoco.MjModel.from_xml_string(xml)


def _initialize_sim_from_cache(env, xml_string=None):
    """robosuite's ``_initialize_sim``, with a copy of an earlier compile of the same XML instead of a new one."""
    import copy

    from robosuite.utils.binding_utils import MjSim

    xml = xml_string if xml_string else env.model.get_xml()
    for processor in env._xml_processors:
        xml = processor(xml)
    model = _MODELS.pop(xml, None)
    if model is None:
        model = _compile(xml)
    _MODELS[xml] = model  # the most recent last
    while len(_MODELS) > _MODELS_KEPT:
        _MODELS.pop(next(iter(_MODELS)))
    env.sim = MjSim(copy.deepcopy(model))
    env.sim.forward()
    env.initialize_time(env.control_freq)


def share_compiled_models(env) -> None:
    """Makes a robosuite env's hard resets copy an earlier compile of the same model instead of recompiling.

    A hard reset rebuilds the model's XML and compiles it (about 0.1 s here, with the
    robot's meshes). MuJoCo's compiler is deterministic, so a copy of the ``MjModel``
    compiled from the same XML string is the model a new compile would give: when the
    task draws nothing into its model (NutAssemblySquare), every reset after the first
    copies instead of compiling. A model that differs per episode (Lift draws its cube's
    size) compiles as before. The last two compiles of the process are kept.

    (robosuite also compiles the robot's own model at every hard reset, to read its joints;
    that compile is left as it is.)

    Example:
        >>> from rfd_torchrl.tasks.robomimic.env import make_robosuite
        >>> env = make_robosuite("NutAssemblySquare", control="absolute")
        >>> share_compiled_models(env); _ = env.reset(); before = env.sim.model._model
        >>> _ = env.reset(); env.sim.model._model is before, len(_MODELS) >= 1    # a new copy of the kept compile
        (False, True)
    """
    import types

    env._initialize_sim = types.MethodType(_initialize_sim_from_cache, env)


def is_accelerated(obj: object) -> bool:
    """Whether :func:`accelerate` swapped ``obj``'s class.

    Example:
        >>> is_accelerated(object())
        False
    """
    return bool(getattr(type(obj), "_rfd_fast", False))


def _swap(obj: object, methods) -> bool:
    if is_accelerated(obj):
        return False
    obj.__class__ = _fast_class(type(obj), methods(type(obj)))
    return True


def accelerate(env) -> bool:
    """Swaps exact fast paths into a robosuite env's robots and controllers; ``True`` if it changed anything.

    Applies to fixed-base robots (cached ``action_dim``), robosuite's composite
    controllers (cached limits and base-site ids) and the OSC arm controller with one
    reference site (each site's Jacobians once per substep). Other classes are left as
    they are. Call it again after a hard reset (robosuite then builds new robots).

    Example:
        >>> from rfd_torchrl.tasks.robomimic.env import make_robosuite
        >>> env = make_robosuite("Lift")
        >>> _ = env.reset(); _ = accelerate(env)
        >>> is_accelerated(env.robots[0]), is_accelerated(env.robots[0].composite_controller)
        (True, True)
    """
    from robosuite.controllers.composite.composite_controller import CompositeController
    from robosuite.controllers.parts.arm.osc import OperationalSpaceController
    from robosuite.robots.fixed_base_robot import FixedBaseRobot

    changed = False
    for robot in getattr(env, "robots", []):
        if isinstance(robot, FixedBaseRobot):
            changed |= _swap(robot, _robot_methods)
        composite = getattr(robot, "composite_controller", None)
        if isinstance(composite, CompositeController):
            changed |= _swap(composite, _composite_methods)
            for controller in composite.part_controllers.values():
                if isinstance(controller, OperationalSpaceController) and getattr(controller, "num_ref_sites", 1) == 1:
                    changed |= _swap(controller, _osc_methods)
    return changed
