"""
Scenario definitions: a vehicle, a start, a box, a filter and a nominal.

A scenario is a YAML file with one top-level key ``scenario``; every field
is optional and falls back to the dataclass defaults of the core (the one
source of defaults). Unknown keys are errors, named with their path::

    scenario:
      name: spiral
      duration_s: 80.0
      control_rate_hz: 200.0
      physics_rate_hz: 1000.0
      actuator: rotors        # or wrench (the paper's ideal actuation)
      plant: {mass_scale: 1.15, external_force_n: [2.0, 0.0, 0.0]}
                              # optional: the simulated vehicle is heavier
                              # than everyone's model, and a wind blows
      vehicle: {mass_kg: 1.5, inertia_kgm2: [0.039, 0.051, 0.102],
                u_min: [...], u_max: [...]}
      initial_state: {position_m: [0, 0, 3], velocity_mps: [0, 0, 0],
                      rpy_rad: [0, 0, 0], body_rates_rps: [0, 0, 0]}
      filter: {safe_box: {min: [...], max: [...]},
               gains: {p_xy: [...], p_z: [...]}, weights: [...], ...}
      nominal: {type: pd_tracker, reference: {...}, gains: {...}}
             | {type: constant, command: [19.67, 0.0, -5.13, 0.0]}

Several vehicles in one fence (``config/two_vehicles.yaml``): a list
``vehicles`` replaces ``initial_state`` and ``nominal``; each entry has a
``name`` (its ROS namespace), an ``initial_state`` and a ``nominal``; every
vehicle is the same ``vehicle`` with the same ``filter``, whose
``neighbors`` block (``separation_m``, ``timeout_s``, ``share``; ``count``
is the number of other vehicles) keeps their centres apart::

      vehicles:
        - {name: quad1, initial_state: {...}, nominal: {...}}
        - {name: quad2, initial_state: {...}, nominal: {...}}
      filter: {neighbors: {separation_m: 1.0}, ...}

The paper's two simulations, as published (ideal wrench actuation, the
input box of Table I), are ``config/spiral_paper.yaml`` and
``config/barrel_roll_paper.yaml``; ``config/spiral.yaml`` and
``config/barrel_roll.yaml`` fly the same on the rotor-level IF750A (four
rotors in [0, 9.75] N with a 30 ms lag, the filter's rotor input set).
:func:`load_scenario` takes such a name or a path.
"""

from dataclasses import dataclass, field, fields
import math
import os

import numpy as np

from .controllers import (ConstantCommand, PDGains, PDTracker, SpiralReference,
                          WaypointReference)
from ..filter.barriers import BarrierGains, SafeBox
from ..filter.safe_set import Geofence, Obstacles
from ..filter.safety_filter import FilterConfig
from ..model.actuator import ACTUATORS
from ..model.dynamics import State
from ..model.vehicle import _one_of, _scalar, _set_scalar, _vec, VehicleParams

PACKAGE = 'quad_cbf_ros'
BUILTIN_SCENARIOS = ('spiral', 'barrel_roll', 'spiral_paper',
                     'barrel_roll_paper', 'obstacles', 'takeoff_land',
                     'two_vehicles')


def config_dir():
    """
    Directory holding the package's YAML files.

    Looked up, in order: ``$QUAD_CBF_ROS_CONFIG``; the source tree next to
    this package; the ament index (``share/quad_cbf_ros/config``); the
    install prefix of the running interpreter.
    """
    env = os.environ.get('QUAD_CBF_ROS_CONFIG')
    if env:
        return env
    here = os.path.dirname(os.path.abspath(__file__))
    src = os.path.normpath(os.path.join(here, '..', '..', '..', 'config'))
    if os.path.isfile(os.path.join(src, os.pardir, 'package.xml')):
        return src
    try:
        from ament_index_python.packages import get_package_share_directory
        share = get_package_share_directory(PACKAGE)
        cand = os.path.join(share, 'config')
        if os.path.isdir(cand):
            return cand
    except Exception:  # noqa: BLE001 - not an ament install
        pass
    import sys
    return os.path.join(sys.prefix, 'share', PACKAGE, 'config')


def _check_keys(path, data, allowed):
    if not isinstance(data, dict):
        raise ValueError(f'{path}: expected a mapping, got {data!r}')
    unknown = sorted(set(data) - set(allowed))
    if unknown:
        raise ValueError(f'{path}: unknown key(s) {unknown}; expected some '
                         f'of {sorted(allowed)}')


def _build(cls, path, data, rename=None, label=None):
    """
    Build dataclass ``cls`` from a mapping, rejecting unknown keys.

    ``label`` is the key the mapping sits under when the dataclass's own
    messages already start with it.
    """
    rename = rename or {}
    data = {} if data is None else data
    names = [f.name for f in fields(cls) if f.init and not f.name.startswith('_')]
    allowed = {rename.get(n, n) for n in names}
    _check_keys(f'{path}.{label}' if label else path, data, allowed)
    inv = {v: k for k, v in rename.items()}
    kwargs = {inv.get(k, k): v for k, v in data.items()}
    try:
        return cls(**kwargs)
    except ValueError as exc:
        raise ValueError(f'{path}.{exc}') from None
    except TypeError as exc:
        raise ValueError(f'{path}: {exc}') from None


@dataclass(frozen=True)
class NominalSpec:
    """
    Which nominal controller a scenario uses, and its settings.

    ``kind`` is 'pd_tracker' (the paper's cascaded PD tracking a spiral) or
    'constant' (a fixed command, e.g. the barrel roll).
    """

    kind: str = 'pd_tracker'
    reference: SpiralReference = field(default_factory=SpiralReference)
    gains: PDGains = field(default_factory=PDGains)
    command: tuple = (19.67, 0.0, -5.13, 0.0)
    #: a waypoint path the PD tracker follows instead of the spiral
    path: object = None

    def build(self, vehicle):
        """Return the controller, a callable ``(t, x) -> u``."""
        if self.kind == 'pd_tracker':
            ref = self.path if self.path is not None else self.reference
            return PDTracker(ref, self.gains, vehicle)
        return ConstantCommand(self.command, vehicle)


@dataclass(frozen=True)
class VehicleRun:
    """
    One vehicle of a multi-vehicle scenario.

    ``name`` is its ROS namespace (``/<name>/odom``, ...) and its key in
    the outputs; ``initial_state`` its start; ``nominal`` its controller.
    """

    name: str
    initial_state: State
    nominal: NominalSpec


@dataclass(frozen=True)
class Plant:
    """
    How the simulated vehicle differs from the model everyone else uses.

    Attributes
    ----------
    mass_scale : float > 0
        The true mass and every inertia are the vehicle's times this.
    external_force_n : tuple of 3 floats
        A constant external force on the vehicle (wind), world frame, N.
    ground_z_m : float or None
        Height of the vehicle's centre standing on flat ground (m); None
        (default): no ground. A vehicle that reaches it stops there (a
        perfectly inelastic contact: velocity and body rates zero) until
        its thrust lifts it.

    """

    mass_scale: float = 1.0
    external_force_n: tuple = (0.0, 0.0, 0.0)
    ground_z_m: object = None

    def __post_init__(self):
        """Validate the fields; raise ValueError naming them."""
        scale = _scalar('mass_scale', self.mass_scale)
        if scale <= 0.0:
            raise ValueError(f'mass_scale: expected a value > 0, got {scale!r}')
        object.__setattr__(self, 'mass_scale', scale)
        if self.ground_z_m is not None:
            object.__setattr__(self, 'ground_z_m',
                               _scalar('ground_z_m', self.ground_z_m))
        object.__setattr__(self, 'external_force_n',
                           _vec('external_force_n', self.external_force_n, 3))

    def vehicle(self, model):
        """Return the VehicleParams that is really flown, from the model's."""
        from dataclasses import replace
        if self.mass_scale == 1.0:
            return model
        return replace(model, mass_kg=model.mass_kg * self.mass_scale,
                       inertia_kgm2=tuple(j * self.mass_scale
                                          for j in model.inertia_kgm2))

    @property
    def force(self):
        """Return the external force as an array (3,), or None when zero."""
        f = np.asarray(self.external_force_n, dtype=float)
        return f if f.any() else None


@dataclass(frozen=True)
class Scenario:
    """A complete, validated scenario (see the module docstring)."""

    name: str = 'spiral'
    duration_s: float = 80.0
    control_rate_hz: float = 200.0
    physics_rate_hz: float = 1000.0
    actuator: str = 'rotors'
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    initial_state: State = field(default_factory=lambda: State(
        position_m=(0.0, 0.0, 3.0)))
    filter_config: FilterConfig = field(default_factory=FilterConfig)
    nominal: NominalSpec = field(default_factory=NominalSpec)
    plant: Plant = field(default_factory=Plant)
    #: the time (s) the filter is told to land (``SafetyFilter.set_landing``);
    #: None: never
    land_at_s: object = None
    #: several vehicles (VehicleRun, at least two) in one fence; () for one.
    #: With them ``initial_state`` and ``nominal`` are the first vehicle's
    vehicles: tuple = ()

    def __post_init__(self):
        """Validate the timing fields, the actuator and the vehicles."""
        _one_of('actuator', self.actuator, ACTUATORS)
        object.__setattr__(self, 'vehicles', tuple(self.vehicles))
        if self.vehicles:
            names = [v.name for v in self.vehicles]
            if len(names) < 2:
                raise ValueError('vehicles: expected at least two, got '
                                 f'{len(names)} (one vehicle: give '
                                 'initial_state and nominal instead)')
            for name in names:
                if not isinstance(name, str) or not name.isidentifier():
                    raise ValueError('vehicles.name: expected a ROS name '
                                     '(letters, digits, underscores), got '
                                     f'{name!r}')
            if len(set(names)) != len(names):
                raise ValueError(f'vehicles.name: expected distinct names, got '
                                 f'{names!r}')
            count = neighbor_count(self.filter_config)
            if count not in (0, len(names) - 1):
                raise ValueError(
                    f'filter.neighbors.count: expected {len(names) - 1} (the '
                    f'other vehicles; 0: no neighbour rows), got {count!r}')
            if self.land_at_s is not None:
                raise ValueError('land_at_s: not supported with several '
                                 'vehicles')
        if self.land_at_s is not None:
            object.__setattr__(self, 'land_at_s',
                               _scalar('land_at_s', self.land_at_s))
        for name in ('duration_s', 'control_rate_hz', 'physics_rate_hz'):
            _set_scalar(self, name, 0.0)
        ratio = self.physics_rate_hz / self.control_rate_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(
                'physics_rate_hz: expected an integer multiple of '
                f'control_rate_hz, got {self.physics_rate_hz!r} for '
                f'{self.control_rate_hz!r}')

    def safe_set(self):
        """
        Return the set a run is scored against (.safe_set.SafeSet).

        The filter's fence and obstacles with the vehicle's radius, without
        the filter's own ``margin_m``.
        """
        from ..filter.safe_set import SafeSet
        cfg = self.filter_config
        return SafeSet(cfg.box, cfg.geofence, cfg.obstacles,
                       cfg.vehicle.radius_m)

    @property
    def is_fleet(self):
        """Tell whether the scenario flies several vehicles."""
        return bool(self.vehicles)

    @property
    def separation_m(self):
        """Return D, the least centre distance of the vehicles (m), or None."""
        if not self.vehicles:
            return None
        return float(self.filter_config.neighbors.separation_m)

    def single(self, i):
        """
        Return the scenario of vehicle i alone (``vehicles`` empty).

        Its filter keeps the fleet's neighbour rows (the node side feeds
        them), its start and nominal are vehicle i's, its name
        ``<name>/<vehicle name>``.
        """
        from dataclasses import replace
        v = self.vehicles[i]
        return replace(self, vehicles=(), initial_state=v.initial_state,
                       nominal=v.nominal, name=f'{self.name}/{v.name}')

    def without_neighbors(self):
        """
        Copy whose filters have no neighbour rows (a control experiment).

        The vehicles, their paths and :attr:`separation_m` stay: the same
        nominal flights, scored against the same D, with nothing keeping
        them apart.
        """
        from dataclasses import replace
        from ..filter.neighbors import Neighbors
        nb = self.filter_config.neighbors
        cfg = replace(self.filter_config, neighbors=Neighbors(
            count=0, separation_m=nb.separation_m, timeout_s=nb.timeout_s,
            share=nb.share))
        return replace(self, filter_config=cfg)

    @property
    def substeps(self):
        """Physics steps per control step."""
        return int(round(self.physics_rate_hz / self.control_rate_hz))

    @property
    def steps(self):
        """Return the number of control steps in ``duration_s``."""
        return int(math.floor(self.duration_s * self.control_rate_hz + 1e-9))

    def with_overrides(self, duration_s=None, control_rate_hz=None):
        """
        Copy with a new duration and/or control rate.

        A control rate that the physics rate is not a multiple of raises
        the physics rate to the nearest multiple above it.
        """
        from dataclasses import replace
        kw = {}
        if duration_s is not None:
            kw['duration_s'] = duration_s
        if control_rate_hz is not None:
            rate = _scalar('control_rate_hz', control_rate_hz)
            if rate <= 0.0:
                raise ValueError(f'control_rate_hz: expected a value > 0, got {rate!r}')
            kw['control_rate_hz'] = rate
            ratio = self.physics_rate_hz / rate
            if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
                kw['physics_rate_hz'] = rate * max(1, math.ceil(ratio))
        return replace(self, **kw) if kw else self


def neighbor_count(cfg):
    """Return the number of neighbours a FilterConfig has rows for."""
    return cfg.neighbors.count


def _state_from(path, data):
    data = {} if data is None else data
    _check_keys(path, data, {'position_m', 'velocity_mps', 'rpy_rad',
                             'quaternion_xyzw', 'body_rates_rps'})
    if 'rpy_rad' in data and 'quaternion_xyzw' in data:
        raise ValueError(f'{path}: give rpy_rad or quaternion_xyzw, not both')
    kw = {k: data[k] for k in ('position_m', 'velocity_mps', 'body_rates_rps')
          if k in data}
    try:
        if 'quaternion_xyzw' in data:
            return State(quaternion_xyzw=data['quaternion_xyzw'], **kw)
        return State.from_euler(rpy_rad=data.get('rpy_rad', (0.0, 0.0, 0.0)),
                                **kw)
    except (TypeError, ValueError) as exc:
        raise ValueError(f'{path}: {exc}') from None


#: the keys of a scenario's ``filter:`` block: FilterConfig's fields (the
#: box and gains under their YAML names, the vehicle from ``vehicle:``)
FILTER_KEYS = ('safe_box', 'gains') + tuple(
    f.name for f in fields(FilterConfig)
    if f.init and f.name not in ('box', 'gains', 'vehicle'))


def filter_config_from_dict(data, vehicle, path='filter', neighbors=0):
    """
    Build a FilterConfig from a mapping (keys of FILTER_KEYS) and a vehicle.

    ``neighbors``: the number of other vehicles, the default ``count`` of
    a ``neighbors`` block.
    """
    data = {} if data is None else dict(data)
    _check_keys(path, data, FILTER_KEYS)
    box = data.pop('safe_box', None)
    # SafeBox and BarrierGains name their fields 'safe_box.min', 'gains.p_z'
    box = _build(SafeBox, path, box, rename={'min_m': 'min', 'max_m': 'max'},
                 label='safe_box')
    gains = _build(BarrierGains, path, data.pop('gains', None), label='gains')
    # Geofence and Obstacles name their fields 'geofence.z_min_m', ...
    if 'geofence' in data:
        data['geofence'] = _build(Geofence, path, data['geofence'],
                                  label='geofence')
    if 'obstacles' in data:
        data['obstacles'] = _build(Obstacles, path, data['obstacles'],
                                   label='obstacles')
    if 'neighbors' in data:
        from ..filter.neighbors import Neighbors
        nb = {} if data['neighbors'] is None else dict(data['neighbors'])
        nb.setdefault('count', neighbors)
        data['neighbors'] = _build(Neighbors, path, nb, label='neighbors')
    try:
        return FilterConfig(box=box, gains=gains, vehicle=vehicle, **data)
    except ValueError as exc:
        raise ValueError(f'{path}.{exc}') from None


def _nominal_from(path, nom, vehicle):
    nom = dict(nom or {})
    _check_keys(path, nom, {'type', 'reference', 'gains', 'command', 'path'})
    kind = nom.get('type', 'pd_tracker')
    if kind not in ('pd_tracker', 'constant'):
        raise ValueError(f"{path}.type: expected 'pd_tracker' or "
                         f"'constant', got {kind!r}")
    spec = NominalSpec(
        kind=kind,
        reference=_build(SpiralReference, f'{path}.reference',
                         nom.get('reference')),
        gains=_build(PDGains, f'{path}.gains', nom.get('gains')),
        command=tuple(nom.get('command', NominalSpec.command)),
        path=(None if nom.get('path') is None else
              _build(WaypointReference, f'{path}.path', nom['path'])))
    try:
        spec.build(vehicle)
    except ValueError as exc:
        raise ValueError(f'{path}.{exc}') from None
    return spec


def _vehicles_from(data, vehicle):
    """Return the VehicleRun tuple of a ``vehicles:`` list."""
    if not isinstance(data, list):
        raise ValueError(f'scenario.vehicles: expected a list, got {data!r}')
    out = []
    for i, item in enumerate(data):
        path = f'scenario.vehicles[{i}]'
        _check_keys(path, item, {'name', 'initial_state', 'nominal'})
        if 'name' not in item:
            raise ValueError(f'{path}.name: missing (the ROS namespace)')
        out.append(VehicleRun(
            name=item['name'],
            initial_state=_state_from(f'{path}.initial_state',
                                      item.get('initial_state')),
            nominal=_nominal_from(f'{path}.nominal', item.get('nominal'),
                                  vehicle)))
    return tuple(out)


def scenario_from_dict(data, source='<dict>'):
    """Build a Scenario from the parsed YAML mapping (with ``scenario:``)."""
    _check_keys(source, data, {'scenario'})
    sc = data['scenario'] or {}
    _check_keys('scenario', sc, {'name', 'duration_s', 'control_rate_hz',
                                 'physics_rate_hz', 'actuator', 'plant', 'vehicle',
                                 'initial_state', 'filter', 'nominal',
                                 'land_at_s', 'vehicles'})
    vehicle = _build(VehicleParams, 'scenario.vehicle', sc.get('vehicle'))
    vehicles = ()
    if 'vehicles' in sc:
        both = [k for k in ('initial_state', 'nominal') if k in sc]
        if both:
            raise ValueError(f'scenario: give {both[0]} in each of vehicles, '
                             'not beside them')
        vehicles = _vehicles_from(sc['vehicles'], vehicle)
        state, spec = vehicles[0].initial_state, vehicles[0].nominal
    else:
        state = _state_from('scenario.initial_state', sc.get('initial_state'))
        spec = _nominal_from('scenario.nominal', sc.get('nominal'), vehicle)
    fcfg = filter_config_from_dict(sc.get('filter'), vehicle,
                                   'scenario.filter',
                                   neighbors=max(0, len(vehicles) - 1))
    kw = {k: sc[k] for k in ('name', 'duration_s', 'control_rate_hz',
                             'physics_rate_hz', 'actuator', 'land_at_s')
          if k in sc}
    try:
        return Scenario(vehicle=vehicle, initial_state=state,
                        filter_config=fcfg, nominal=spec,
                        plant=_build(Plant, 'scenario.plant', sc.get('plant')),
                        vehicles=vehicles, **kw)
    except ValueError as exc:
        raise ValueError(f'scenario.{exc}') from None


def scenario_path(name_or_path):
    """Path of a built-in scenario name, or the given path itself."""
    if os.path.sep in name_or_path or name_or_path.endswith(('.yaml', '.yml')):
        return name_or_path
    return os.path.join(config_dir(), f'{name_or_path}.yaml')


def load_scenario(name_or_path):
    """Load a scenario from a built-in name (see BUILTIN_SCENARIOS) or a path."""
    import yaml
    path = scenario_path(name_or_path)
    if not os.path.isfile(path):
        raise ValueError(f'scenario: no file {path!r} (built-in names: '
                         f'{", ".join(BUILTIN_SCENARIOS)})')
    with open(path, encoding='utf-8') as fh:
        data = yaml.safe_load(fh)
    return scenario_from_dict(data, source=path)
