"""The tracker: the gateway's published estimate, one robust MAP update per round.

Each round's single-frame solve (any :class:`~solver.api.Solver`, kept as ``raw``) only
seeds and checks the track; the published pose is the posterior of a motion and clock
model combined with the round's ranges:

* **State** per agent: its limb direction (a unit vector, errors in a transported tangent
  basis) and angular rate; per clock group: the range offset and its rate. Components
  (agents linked by the chain or a clock group) are independent, as in the solver.
* **Motion model**: nearly constant angular rate, white angular acceleration of density
  ``angle_accel_psd`` (rad²/s³). Why this default: a limb swinging at 1 Hz with 1 rad of
  amplitude accelerates by up to 40 rad/s², walking arms by 5–20; for a white-noise model
  the density is about a² · T with T the update period, 25 rad²/s³ at 100 Hz covers calm
  motion, and the adaptive factor (below) raises it for brisk motion (a 3 Hz, 1 rad swing
  is 355 rad/s², a factor ≈ 50).
* **Clock model**: a group's range offset is what the driver leaves after its coarse
  reference (``drivers.ranges``: the median rx − tx of the group's reference blink).
  The driver's offset step of each round (``RoundRanges.offset_steps_m``) carries it
  over from the previous round as the group's clock implies, so the offset follows the
  clock's phase: random-walk frequency (white acceleration ``offset_accel_psd``,
  m²/s³, its scale adapted online as the limbs' is) plus white phase noise
  ``offset_phase_std_m`` per round. A round without a step (first round, reboot, late
  round, clock relock, long gap) frees the offset and its rate: the free per-round
  offset of the single-frame solve. An offset whose ranges' robust (median) residual is
  beyond 5 σ of its prior is also freed for the round (:mod:`solver.kernels.track`).
* **Adaptation**: per agent and group the squared correction, normalised by its prior,
  is compared with its expectation every round; the process noise scale s moves as
  log s += ``adapt_gain`` · (min(ratio, 4) − 1), within [``adapt_min``, ``adapt_max``]:
  brisk motion raises it within a few rounds, calm motion lets it decay to a prior as
  tight as the motion allows. Measured (paper arm, 100 Hz, ``uwb-sim --motion random``):
  the scale settles at 0.05–0.3 and the tracked RMSE is half the single-frame bound.
* **Robust weights**: see :mod:`solver.kernels.track`; the prior probability of NLOS of
  each range comes from its quality byte by the logistic map of :class:`TrackerSettings`.
* **Lost track**: a component whose ranges mostly disagree with it, or whose raw solve
  disagrees (beyond a χ² gate on both covariances) while fitting its ranges well, for
  ``reinit_after`` rounds in a row, is re-initialised from the raw solve. A single
  mirror jump of the raw solve therefore never moves the track.
* **Coasting and validity**: an agent with fewer ranges accepted than its unknowns
  (two angles, plus its group's offset when it alone carries it) coasts on the prior; it
  stays ``valid`` while its position σ (√ trace of the covariance) is at most
  ``max_position_std_m``, and is flagged ``coasting``.

Units: SI throughout (m, s, rad).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

from solver.api import Angles, Measurements, SolveResult, fast_constructor
from solver.body import Body
from solver.errors import OptionError

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

#: χ² gate (per agent, 3 dof, p = 0.999) for the raw solve against the track.
RAW_GATE_CHI2 = 16.3
#: Largest χ²/dof of a single-round solve that may overrule a track.
RAW_FIT_CHI2 = 4.0
#: Raw solve statuses whose fit may overrule a track (the solver fitted the round).
_RAW_FIT_STATUSES = frozenset({"ok", "max_iterations", "deadline", "reinitialised"})
#: Initial standard deviations of a new track: from the raw solve's covariance, but at
#: least these (rad, rad/s, m, m/s).
INIT_ANGLE_STD_RAD = 0.01
INIT_RATE_STD_RAD_S = 3.0
INIT_OFFSET_STD_M = 0.02
INIT_OFFSET_RATE_STD_M_S = 1.0
#: Variance of a new track's offset when the raw solve has none (m²): unconstrained.
UNKNOWN_OFFSET_VAR_M2 = 1.0


@dataclass(frozen=True)
class TrackerSettings:
    """The tracker's model and its robust weights (``[tracker]`` in the gateway's
    configuration; each field documented there and in ``docs/tracking.md``).

    Raises (from :meth:`validated`): OptionError naming the field.
    """

    angle_accel_psd: float = 25.0
    offset_accel_psd: float = 2.0
    offset_phase_std_m: float = 0.003
    adapt_gain: float = 0.3
    adapt_min: float = 0.05
    adapt_max: float = 400.0
    nlos_mean_m: float = 0.08
    nlos_prior_good: float = 0.03
    nlos_prior_bad: float = 0.9
    quality_mid: float = 110.0
    quality_width: float = 15.0
    max_position_std_m: float = 0.05
    reinit_after: int = 5

    def validated(self) -> TrackerSettings:
        """This value, after checking every field's range."""
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "reinit_after":
                if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                    raise OptionError(f"reinit_after: {v!r} must be an integer ≥ 1")
                continue
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise OptionError(f"{f.name}: {v!r} must be a finite number")
        for name in ("angle_accel_psd", "offset_accel_psd", "nlos_mean_m", "quality_width",
                     "max_position_std_m"):
            if getattr(self, name) <= 0:
                raise OptionError(f"{name}: {getattr(self, name)} must be > 0")
        if self.offset_phase_std_m < 0 or self.adapt_gain < 0:
            raise OptionError("offset_phase_std_m and adapt_gain must be ≥ 0")
        if not 0 < self.adapt_min <= 1 <= self.adapt_max:
            raise OptionError(f"adapt_min, adapt_max: {self.adapt_min}, {self.adapt_max} "
                              "must satisfy 0 < adapt_min ≤ 1 ≤ adapt_max")
        for name in ("nlos_prior_good", "nlos_prior_bad"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise OptionError(f"{name}: {getattr(self, name)} must be in [0, 1)")
        return self

    def nlos_prior_table(self) -> FloatArray:
        """Prior probability of NLOS for each quality byte 0..255 (256 values): a logistic
        step from ``nlos_prior_bad`` (low quality) to ``nlos_prior_good``, centred on
        ``quality_mid`` with width ``quality_width``. Quality 0 (not received) is 0: such
        a range has no weight anyway."""
        q = np.arange(256, dtype=np.float64)
        step = 1.0 / (1.0 + np.exp((q - self.quality_mid) / self.quality_width))
        table = self.nlos_prior_good + (self.nlos_prior_bad - self.nlos_prior_good) * step
        table[0] = 0.0
        return np.ascontiguousarray(table)


@dataclass(frozen=True)
class TrackResult:
    """The tracker's estimate of one round, agents in body order.

    Attributes:
        solution: the tracked estimate as a :class:`SolveResult` (angles, positions,
            position covariance m², offsets m, validity); iterations, convergence,
            status and fit figures are the raw solve's.
        raw: the round's single-frame solve.
        raw_residual_m: per agent, RMS of the raw solve's range residuals, m.
        coasting: per agent, fewer ranges accepted than unknowns (the prior carried it).
        ranges_used: per agent, ranges accepted (line-of-sight responsibility ≥ ½).
        ranges_rejected: per agent, ranges received but rejected as NLOS this round.
        state: per agent "tracking", "init" (first round of a track) or "none".
        reinitialised: components re-initialised from the raw solve before this round.
    """

    solution: SolveResult
    raw: SolveResult
    raw_residual_m: FloatArray
    coasting: BoolArray
    ranges_used: IntArray
    ranges_rejected: IntArray
    state: tuple[str, ...]
    reinitialised: int


class Tracker:
    """The per-gateway tracker for one body (see the module docstring).

    Args:
        body: the body model.
        settings: model and robust-weight settings.

    Raises:
        OptionError: a setting out of range (named).
    """

    def __init__(self, body: Body, settings: TrackerSettings | None = None) -> None:
        from solver.production import pack_body

        self.body = body
        self.settings = (settings or TrackerSettings()).validated()
        pb = pack_body(body)
        self._pb = pb
        na, ng, nr = pb.n_agents, pb.n_groups, pb.n_anchors
        nc = len(pb.comp_ptr) - 1
        self._nc = nc
        comp_of = np.empty(na, dtype=np.int64)
        glocal = np.full(na, -1, dtype=np.int64)
        npos_max = 1
        for c in range(nc):
            agents = pb.comp_agents[pb.comp_ptr[c]:pb.comp_ptr[c + 1]]
            groups = list(pb.comp_groups[pb.comp_gptr[c]:pb.comp_gptr[c + 1]])
            comp_of[agents] = c
            for a in agents:
                if pb.group[a] >= 0:
                    glocal[a] = groups.index(int(pb.group[a]))
            npos_max = max(npos_max, 2 * len(agents) + len(groups))
        self._comp_agents = [pb.comp_agents[pb.comp_ptr[c]:pb.comp_ptr[c + 1]].copy()
                             for c in range(nc)]
        self._comp_groups = [pb.comp_groups[pb.comp_gptr[c]:pb.comp_gptr[c + 1]].copy()
                             for c in range(nc)]
        # which agents alone carry their group's offset (an extra unknown of their own)
        members = np.bincount(pb.group[pb.group >= 0], minlength=max(ng, 1))
        alone = (pb.group >= 0) & (members[np.maximum(pb.group, 0)] == 1)
        unknowns = np.ascontiguousarray(np.where(alone, 3, 2), dtype=np.int64)
        self._sigma = np.ascontiguousarray(body.sigma_matrix, dtype=np.float64)
        # The state, the body and the settings in the kernels' packed layout
        # (solver.kernels.track): the attributes below are views of the buffers.
        from solver.kernels import track as kt  # numba's import; nothing compiles here

        nb = max(ng, 1)
        n2 = 2 * npos_max
        shapes = kt.slot_shapes(na, nr, nb, nc, n2)
        body_int = {kt.C_COMP_PTR: pb.comp_ptr, kt.C_COMP_AGENTS: pb.comp_agents,
                    kt.C_COMP_GPTR: pb.comp_gptr, kt.C_COMP_GROUPS: pb.comp_groups,
                    kt.C_LOC: pb.loc, kt.C_PARENT: pb.parent, kt.C_GROUP: pb.group,
                    kt.C_ANC_PTR: pb.anc_ptr, kt.C_ANC_IDX: pb.anc_idx}
        body_float = {kt.K_ANCHORS: pb.anchors, kt.K_LENGTHS: pb.lengths, kt.K_BASE: pb.base}
        for slot, arr in (body_int | body_float).items():
            shapes[slot] = arr.shape
        self._lay = np.zeros((kt.N_SLOTS, 4), dtype=np.int64)
        self._fs, v = _packed(range(kt.F_U, kt.F_PRIOR + 1), shapes, self._lay, np.float64)
        (self._U, self._E, self._W, self._B, self._BR, self._P, self._Up, self._Ep,
         self._Wp, self._Bp, self._BRp, self._Pp, self._scale_agent, self._scale_group,
         self._pos, self._cov, _, _, _, _, _, self._raw_offsets, self._steps, _, _) = v
        self._scale_agent[:] = 1.0
        self._scale_group[:] = 1.0
        self._pos[:] = math.nan
        self._cov[:] = math.nan
        self._steps[:] = math.nan  # the round's offset steps, m (NaN: none)
        self._is, v = _packed(range(kt.I_USED, kt.I_AGE + 1), shapes, self._lay, np.int64)
        #: cumulative rejected ranges per (agent, anchor), for the status
        self.rejected = v[1]
        self._disagree, self._age = v[4], v[5]  # per component: rounds disagreeing, old
        self._ci, v = _packed(range(kt.C_COMP_PTR, kt.C_SETTINGS + 1), shapes, self._lay,
                              np.int64)
        for slot, arr in body_int.items():
            v[slot - kt.C_COMP_PTR][...] = arr
        v[kt.C_GLOCAL - kt.C_COMP_PTR][:] = glocal
        v[kt.C_COMP_OF - kt.C_COMP_PTR][:] = comp_of
        v[kt.C_UNKNOWNS - kt.C_COMP_PTR][:] = unknowns
        v[kt.C_SETTINGS - kt.C_COMP_PTR][kt.SI_REINIT_AFTER] = self.settings.reinit_after
        self._cf, v = _packed(range(kt.K_ANCHORS, kt.K_SETTINGS + 1), shapes, self._lay,
                              np.float64)
        for slot, arr in body_float.items():
            v[slot - kt.K_ANCHORS][...] = arr
        v[kt.K_NLOS_TABLE - kt.K_ANCHORS][:] = self.settings.nlos_prior_table()
        st = self.settings
        v[kt.K_SETTINGS - kt.K_ANCHORS][:] = _settings_row(kt, st)
        self._no_quality = np.zeros((na, nr), dtype=np.uint8)
        self._live = np.zeros(nc, dtype=bool)  # component has a track
        self._all_live = self._any_live = False  # of _live, after each update
        self._group_names = body.groups
        self._t: float | None = None
        self._predicted = False
        #: tracks started or restarted (per component) since construction
        self.tracks_started = 0
        self._kt: Any = kt  # the kernels compile at their first call
        self._entries: dict[Any, Any] = {}
        self._state_names: dict[bytes, tuple[str, ...]] = {}

    # -- lifecycle -----------------------------------------------------------------
    def reset(self) -> None:
        """Forget every track (hub reboot, long gap): the next round starts from its raw
        solve."""
        self._live[:] = False
        self._all_live = self._any_live = False
        self._age[:] = 0
        self._disagree[:] = 0
        self._scale_agent[:] = 1.0
        self._scale_group[:] = 1.0
        self._t = None
        self._predicted = False

    def warm_up(self, measurements: Measurements, raw: SolveResult) -> None:
        """Compile (or load) every kernel a round calls, with the types of this round's
        arrays, on a scratch tracker: a start, then predictions and updates with every
        track forced alive (a scratch track may well be dropped on synthetic data, and a
        kernel first compiled in the live loop would stall it for tens of seconds).
        This tracker's state is not touched."""
        scratch = Tracker(self.body, self.settings)
        scratch.update(0.0, measurements, raw)  # starts the tracks from the raw solve
        for k in range(1, 3):
            scratch._live[:] = True
            scratch._any_live = scratch._all_live = True
            scratch.predict(0.01 * k)
            scratch.update(0.01 * k, measurements, raw)

    def _call(self, kernel: Any, *args: Any) -> Any:
        """``kernel(*args)`` through its compiled entry point after the first call:
        numba's dispatcher would type each of the ~25 arguments on every call (≈ 10 µs
        a round). Every call site passes the same types every time (contiguous float64
        / int64 / uint8 arrays, Python floats, ints and bools), which is what makes the
        cached entry point valid."""
        entry = self._entries.get(kernel)
        if entry is not None:
            return entry(*args)
        from solver.production import compiled_entry

        res = kernel(*args)
        entry = compiled_entry(kernel, args)
        if entry is not None:
            self._entries[kernel] = entry
        return res

    # -- per round -----------------------------------------------------------------
    def predict(self, t_s: float,
                offset_steps_m: Mapping[str, float] | None = None) -> Angles | None:
        """The state moved on to hub time ``t_s`` (s); its angles are the raw solve's warm
        start (None while no component has a track; NaN for components without one).

        ``offset_steps_m``: clock group → the round's offset step from the driver
        (:attr:`drivers.ranges.RoundRanges.offset_steps_m`, m), which carries each
        group's offset over from the previous round; a group without a finite step
        (None: every group) has its offset and rate freed.
        """
        if self._t is None or not self._any_live:
            self._predicted = False
            return None
        dt = max(float(t_s - self._t), 0.0)
        na = self._pb.n_agents
        az, po = np.empty(na), np.empty(na)
        steps = self._steps
        if offset_steps_m:
            for g, name in enumerate(self._group_names):
                steps[g] = offset_steps_m.get(name, math.nan)
        else:
            steps[:] = math.nan
        self._call(self._kt.predict, dt, self._fs, self._ci, self._cf, self._lay,
                   self._live, az, po)
        self._predicted = True
        angles = _new_angles()
        angles.__dict__.update(azimuth=az, polar=po)
        return angles

    def update(self, t_s: float, measurements: Measurements, raw: SolveResult) -> TrackResult:
        """Combine the round's ranges with the prediction (call :meth:`predict` first).

        Args:
            t_s: the round's hub time, s.
            measurements: the round's ranges (body order, m) and quality bytes.
            raw: the round's single-frame solve (warm-started from :meth:`predict`).
        """
        if not self._predicted:
            # no prediction for this round: no track can go on
            self._live[:] = False
        self._predicted = False
        ranges = _f64(measurements.ranges_m)
        sigma = self._sigma if measurements.sigma_m is None else _f64(measurements.sigma_m)
        quality = measurements.quality
        has_q = quality is not None
        if quality is None:
            quality = self._no_quality
        elif quality.dtype != np.uint8 or not quality.flags.c_contiguous:
            quality = np.ascontiguousarray(quality, dtype=np.uint8)
        reinit = 0
        raw_valid = raw.valid
        if not self._all_live:
            for c in np.flatnonzero(~self._live).tolist():
                if raw_valid[self._comp_agents[c]].all():
                    self._start(c, raw)
                    reinit += 1
        offsets = self._raw_offsets
        raw_offsets = raw.offsets_m
        for i, g in enumerate(self._group_names):
            offsets[i] = raw_offsets.get(g, math.nan)
        na = self._pb.n_agents
        az, po = np.empty(na), np.empty(na)
        valid, coasting = np.empty(na, dtype=np.bool_), np.empty(na, dtype=np.bool_)
        used, rejected_now = np.empty(na, dtype=np.int64), np.empty(na, dtype=np.int64)
        pos, cov = np.empty((na, 3)), np.empty((na, 3, 3))
        codes = np.empty(na, dtype=np.int8)
        raw_res = np.empty(na)
        n_live = self._call(self._kt.round_update, ranges, sigma, quality, has_q, _fits(raw),
                            raw_valid, _f64(raw.positions_m), _f64(raw.covariance_m2),
                            self._fs, self._is, self._ci, self._cf, self._lay, self._live,
                            pos, cov, az, po, valid, coasting, used, rejected_now, codes,
                            raw_res)
        self._t = float(t_s)
        self._all_live = n_live == self._nc
        self._any_live = n_live > 0
        # Built by filling __dict__ (see solver.api.fast_constructor): ≈ 6 µs less a round
        angles = _new_angles()
        angles.__dict__.update(azimuth=az, polar=po)
        solution = _new_solution()
        solution.__dict__.update(
            angles=angles, positions_m=pos,
            offsets_m=dict(zip(self._group_names, self._B.tolist(), strict=False)),
            iterations=raw.iterations, converged=raw.converged,
            residual_rms_m=raw.residual_rms_m, covariance_m2=cov, valid=valid,
            chi2_per_dof=raw.chi2_per_dof, status=raw.status)
        out = _new_track_result()
        out.__dict__.update(solution=solution, raw=raw, raw_residual_m=raw_res,
                            coasting=coasting, ranges_used=used, ranges_rejected=rejected_now,
                            state=self._states(codes), reinitialised=reinit)
        return out

    # -- helpers -------
    def _states(self, codes: NDArray[np.int8]) -> tuple[str, ...]:
        """Each agent's track state by name, from the kernel's codes (one tuple per
        distinct combination, built once)."""
        key = codes.tobytes()
        state = self._state_names.get(key)
        if state is None:
            names = self._kt.STATE_NAMES
            state = tuple(names[c] for c in codes.tolist())
            self._state_names[key] = state
        return state

    def _start(self, c: int, raw: SolveResult) -> None:
        """A new track of component c from the raw solve, as this round's prediction."""
        from solver.kernels.geometry import tangent_basis

        agents = self._comp_agents[c]
        groups = self._comp_groups[c]
        u = _unit(raw.angles.azimuth[agents], raw.angles.polar[agents])
        self._Pp[c] = 0.0
        npos = 2 * len(agents) + len(groups)
        cov = np.asarray(raw.covariance_m2)
        for k, a in enumerate(agents):
            self._Up[a] = u[k]
            tangent_basis(self._Up, a, self._Ep)
            self._Wp[a] = 0.0
            self._scale_agent[a] = 1.0
            tr = float(np.trace(cov[a])) if np.isfinite(cov[a]).all() else 0.0
            var = max(2.0 * tr / self.body.lengths[a] ** 2, INIT_ANGLE_STD_RAD ** 2)
            self._Pp[c, 2 * k, 2 * k] = self._Pp[c, 2 * k + 1, 2 * k + 1] = var
            for i in (2 * k, 2 * k + 1):
                self._Pp[c, npos + i, npos + i] = INIT_RATE_STD_RAD_S ** 2
        names = self.body.groups
        for m, g in enumerate(groups):
            b = raw.offsets_m.get(names[g], math.nan)
            i = 2 * len(agents) + m
            self._Bp[g] = b if math.isfinite(b) else 0.0
            self._BRp[g] = 0.0
            self._scale_group[g] = 1.0
            self._Pp[c, i, i] = (INIT_OFFSET_STD_M ** 2 if math.isfinite(b)
                                 else UNKNOWN_OFFSET_VAR_M2)
            self._Pp[c, npos + i, npos + i] = INIT_OFFSET_RATE_STD_M_S ** 2
        self._live[c] = True
        self._age[c] = 0
        self._disagree[c] = 0
        self.tracks_started += 1


_new_angles = fast_constructor(Angles)
_new_solution = fast_constructor(SolveResult)


def _unit(az: FloatArray, po: FloatArray) -> FloatArray:
    st, ct, sp, cp = np.sin(az), np.cos(az), np.sin(po), np.cos(po)
    return np.stack([ct * sp, st * sp, cp], axis=-1)


def _fits(raw: SolveResult) -> bool:
    """The single-round solve fitted its ranges: a status that means it did, and a χ²
    per degree of freedom within :data:`RAW_FIT_CHI2` (a solve through many NLOS ranges
    is not one to restart a track from)."""
    chi2 = raw.chi2_per_dof
    return raw.status in _RAW_FIT_STATUSES and (chi2 != chi2 or chi2 <= RAW_FIT_CHI2)


def _packed(slots: range, shapes: dict[int, tuple[int, ...]], lay: IntArray,
            dtype: type) -> tuple[NDArray[Any], list[NDArray[Any]]]:
    """One zeroed buffer of ``dtype`` holding ``slots`` one after the other with their
    ``shapes``, each slot's (start, sizes) written into its row of ``lay``; returns the
    buffer and a view of each slot, in order."""
    total = sum(math.prod(shapes[k]) for k in slots)
    buf: NDArray[Any] = np.zeros(total, dtype=dtype)
    views = []
    start = 0
    for k in slots:
        shape = shapes[k]
        n = math.prod(shape)
        lay[k, 0] = start
        lay[k, 1:1 + len(shape)] = shape
        views.append(buf[start:start + n].reshape(shape))
        start += n
    return buf, views


def _settings_row(kt: Any, s: TrackerSettings) -> list[float]:
    """The float settings slot of the packed layout (:mod:`solver.kernels.track`)."""
    row = [0.0] * kt.N_SETTINGS
    row[kt.S_PRIOR_GOOD] = s.nlos_prior_good
    row[kt.S_NLOS_MEAN] = s.nlos_mean_m
    row[kt.S_ADAPT_GAIN] = s.adapt_gain
    row[kt.S_ADAPT_MIN] = s.adapt_min
    row[kt.S_ADAPT_MAX] = s.adapt_max
    row[kt.S_GATE] = RAW_GATE_CHI2
    row[kt.S_MAX_STD] = s.max_position_std_m
    row[kt.S_Q_ANGLE] = s.angle_accel_psd
    row[kt.S_Q_OFFSET] = s.offset_accel_psd
    row[kt.S_PHASE_VAR] = s.offset_phase_std_m ** 2
    return row


def _f64(a: FloatArray) -> FloatArray:
    """``a`` as a C-contiguous float64 array (itself when it already is one)."""
    if a.dtype == np.float64 and a.flags.c_contiguous:
        return a
    return np.ascontiguousarray(a, dtype=np.float64)


_new_track_result = fast_constructor(TrackResult)
