"""Fouling and wear detection, pure (issue 16.4): what the dynamic model cannot explain is a finding.

The load estimator (``tvc.control.load_estimator``) solves three equations (the legs' forces) for three
unknowns: the thrust T and a lateral force f at the duct. A force on leg i that the model does not know (a
friction) moves the estimate along that leg's column of A⁻¹·J_Lᵀ (``LoadEstimate.thrust_per_leg``, about
1 N of thrust per N, and ``lateral_per_leg``, about 0.5 N lateral). Over a sliding window (``window_s``: 0.8 s
of estimates at 50 Hz) the detector fits, by weighted least squares, y_k = (T_k, f_k − m(α_k, β_k)), where m
is the lateral residual learned over the tilt plane (``ResidualMap``: what a wrong duct table, masses or a
sensor bias make the model get wrong at each pose; it takes tens of seconds to follow, a rope catches in one):

- the duct: a constant lateral force (a rope, weed);
- leg i: a force on leg i that follows its speed, c·tanh(L̇/v₀) + b·L̇ (Coulomb and viscous friction, wear),
  through that leg's column, beside a constant lateral level (only what follows the speed is friction).

The thrust's level is a nuisance of every fit, with a step wherever the thrust estimate jumps between two
estimates (the autopilot's throttle); there is no ramp: over a window it would look like a leg's speed. Each
fit's two parameters (N: the lateral force; c and b·``speed_ref_mm_s``) are tested for how far they lie beyond
a tolerance (``tolerance_n``, ``friction_tolerance_n``), in the metric of their covariance: a chi-square
statistic with 2 degrees of freedom, against the level that noise alone passes with probability
``false_alarm`` per test (``scipy.special.chdtri``, the inverse survival function ``scipy.stats.chi2.isf``
calls, without scipy.stats's 0.9 s import). Each estimate's σ grows with the tilt acceleration (a wrong inertia
model), and the covariance is scaled by the window's own residual when that is larger than the σ say.

A leg whose test passes is that leg's friction (it is tested only while it moves, ``moving_mm_s``, a fit
that would give it energy is not friction, and it must fit better than a lateral load that steps somewhere in
the window: a rope catching mid-window); otherwise a lateral load beyond the tolerance is the duct's. A leg
that slides one way all window long makes a constant lateral load as well: it can be reported as the duct
until the leg reverses, and the duct finding is then withdrawn for the leg's. A finding is raised after
``confirm`` agreeing tests and cleared after ``clear_s`` of tests below half the alarm level (a leg's only
while it reverses: a leg that does not move shows no friction). One leg finding at a time: a leg that sticks
jerks the platform, and the other legs' forces then follow their speeds too.

Issue 25's options are off by default: ``ISSUE25`` (the inertia as a nuisance, the map's learning gated) and
``CHANGE`` (each explanation a change at some estimate of the window). ``LoadMonitor`` leaves out of the judgment,
and counts, the estimates whose window held late ticks (``LATE_SETTLE_NS``, ``DetectorSettings.holes_max``).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace

import numpy as np
from scipy.special import chdtri

from tvc.config import Config
from tvc.control.load_estimator import LoadEstimate, LoadEstimator
from tvc.control.status import Fault, LoadsRecord, ServiceState, TickStatus
from tvc.faults import FaultKind
from tvc.units import NS_PER_S

DUCT = 3  # the hypotheses: legs 0-2, then the duct
_NOTHING = ((False, False, False), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (False, False, False))


@dataclass(frozen=True)
class DetectorSettings:
    window_s: float = 0.8  # the estimates fitted together
    min_window_s: float = 0.3  # no test on less
    holes_max: float = 0.25  # no test while more than this share of the window's estimates were left out (late ticks)
    tolerance_n: float = 10.0  # the lateral load beyond the learned residual that is not yet a finding
    friction_tolerance_n: float = 3.0  # a leg's force that follows its speed (c, and b at ``speed_ref_mm_s``)
    false_alarm: float = 1e-5  # probability per test (50 Hz) that noise alone passes the alarm level (3 in a row: a finding)
    confirm: int = 3  # agreeing tests (0.06 s) before a finding is raised
    clear_s: float = 3.0  # tests below half the alarm level this long clear a finding (a leg's: while it reverses)
    sign_speed_mm_s: float = 3.0  # v₀ of tanh(L̇/v₀): the Coulomb force's sign
    moving_mm_s: float = 5.0  # a leg's friction is tested only while its RMS speed over the window is at least this
    thrust_jump_n: float = 12.0  # a thrust estimate this far from the one before: a thrust step (a nuisance of the fit)
    thrust_jumps_max: int = 8
    speed_ref_mm_s: float = 50.0  # the viscous term's scale (b·50 mm/s in N)
    sigma_floor_n: float = 1.0  # the smallest σ an estimate is weighted with
    accel_sigma_n_s2: float = 24.0  # and its σ grows by this per rad/s² of tilt acceleration (a wrong inertia model;
    # the feedforward makes the legs follow the limiter's acceleration steps crisply, and a wrong inertia shows in full).
    # It hides a 70 N Coulomb friction on a circle (issue 25); ``ISSUE25`` has the inertia as a nuisance and 2 N
    map_step_deg: float = 3.0  # the learned lateral residual's grid over (α, β)
    map_reach_deg: float = 24.0
    map_memory: float = 500.0  # samples a node averages over (10 s of dwell at 50 Hz)
    map_accel_max_rad_s2: float = 1.0  # learned only from estimates with less tilt acceleration than this
    # issue 25's options (``ISSUE25``; off here, the 16.4 detector: with them on, the demo raised a false leg finding)
    inertia_nuisance: bool = False  # a wrong mass and inertia (A⁻¹·M·q̈ times a scale) is a nuisance of every fit
    learn_gate: float = math.inf  # the map learns only while every statistic stays below this share of the level ...
    learn_delay_s: float = 0.0  # ... from an estimate's test until this much later (a load that catches is not learned)
    map_unknown_sigma_n: float = 0.0  # the lateral residual's σ where nothing was learned yet (the model's error there)
    map_known: float = 10.0  # learned from this many estimates (the nodes' interpolated weight), a pose is known
    reversal_for_coulomb: bool = False  # a leg's Coulomb term is fitted only if it reversed in the window
    moving_by_spread: bool = False  # "moving" is the speed's standard deviation over the window, not its RMS
    # the change detector (``CHANGE``): every explanation is a change of the reference at some estimate of the window
    change_detector: bool = False
    before_s: float = 0.2  # a change of the lateral load is tested with at least this much of the window before it
    after_s: float = 0.08  # and every change with at least this much after it
    margin: float = 12.0  # a leg's change must fit within this (chi-square) of a free step of all three channels, and
    # better by this than a thrust step with a lateral step of ``step_sigma_n`` (more where the map knows little)
    step_sigma_n: float = 3.0
    throttle_share: float = 0.2  # a thrust jump is the throttle's (a nuisance) if the lateral load moved less than this share


# issue 25's detector, measured by ``python3 -m tests.bench.loads_sweep --detector issue25``: the inertia as a nuisance,
# the map's learning delayed and gated, its unknown poses weighed as such, a level of 27.6 (docs/model-in-the-loop.md)
ISSUE25 = DetectorSettings(
    accel_sigma_n_s2=2.0,
    false_alarm=1e-6,
    inertia_nuisance=True,
    learn_gate=0.3,
    learn_delay_s=0.5,
    map_unknown_sigma_n=20.0,
    reversal_for_coulomb=True,
    moving_by_spread=True,
    moving_mm_s=8.0,
)

# the change detector: ``ISSUE25``'s σ, level and map, each explanation a change at some estimate of the window (a
# generalized likelihood ratio), a leg's against a free step and a throttle step (docs/model-in-the-loop.md)
CHANGE = replace(ISSUE25, change_detector=True)


@dataclass(frozen=True)
class Scores:
    duct_score: float
    leg_scores: tuple[float, float, float]
    threshold: float
    lateral_n: tuple[float, float]  # the duct fit (beyond the learned residual)
    friction_n: tuple[float, float, float]  # each leg's Coulomb fit
    viscous_nsm: tuple[float, float, float]  # each leg's viscous fit
    best: int | None  # the explanation the window points at (0-2 a leg, DUCT), None: none
    reversed: tuple[bool, bool, bool]  # the leg moved both ways in the window: its friction would show
    friction_force_n: tuple[float, float, float]  # RMS over the window of each leg's fitted friction force
    speed_mm_s: tuple[float, float, float]  # each leg's RMS speed over the window
    moving: tuple[bool, bool, bool]  # fast enough for its friction test
    judged: bool = True  # False: not tested, the window held late ticks (``FoulingDetector.leave_out``)


@dataclass(frozen=True)
class ResidualMapState:
    """A ``ResidualMap``'s arrays as a record (issue 25.3, commissioning): node (a, b) at α = −reach + a·step,
    β = −reach + b·step is entry a·nodes + b of each tuple (row-major); ``weight`` is how much it learned (samples)."""

    step_deg: float
    reach_deg: float
    nodes: int  # per axis
    mean_i_n: tuple[float, ...]
    mean_j_n: tuple[float, ...]
    weight: tuple[float, ...]


class ResidualMap:
    """What the model gets wrong about the lateral load where it is right about everything else: learned over
    the tilt plane (bilinear on a grid), slowly (``map_memory``), from estimates without much acceleration and
    while nothing is found. A rope that catches changes the lateral load within a second; the map takes tens of
    seconds of dwell to follow. Nodes ``frozen`` (a commissioned reference, ``load``) learn nothing more."""

    def __init__(self, s: DetectorSettings) -> None:
        self.s = s
        n = 2 * round(s.map_reach_deg / s.map_step_deg) + 1
        self._table = np.zeros((n, n, 3))  # per node: the mean (i, j) and the weight, read together by ``lookup``
        self.mean = self._table[:, :, :2]
        self.weight = self._table[:, :, 2]
        self.frozen = np.zeros((n, n), dtype=bool)
        self._step = math.radians(s.map_step_deg)
        self._origin = math.radians(s.map_reach_deg)
        self._n = n

    def export(self) -> ResidualMapState:
        """The map's arrays as a record (what ``load`` takes back)."""
        return ResidualMapState(
            self.s.map_step_deg,
            self.s.map_reach_deg,
            self._n,
            tuple(float(x) for x in self.mean[:, :, 0].ravel()),
            tuple(float(x) for x in self.mean[:, :, 1].ravel()),
            tuple(float(x) for x in self.weight.ravel()),
        )

    def load(self, state: ResidualMapState, freeze_weight: float = math.inf) -> int:
        """Take a recorded map's arrays; nodes that learned at least ``freeze_weight`` samples are frozen (the
        reference: online learning leaves them). Returns how many were frozen. ValueError names a field that does
        not fit this map's grid."""
        n = self._n
        if state.step_deg != self.s.map_step_deg or state.reach_deg != self.s.map_reach_deg or state.nodes != n:
            raise ValueError(
                f"map grid: step_deg {state.step_deg}, reach_deg {state.reach_deg}, nodes {state.nodes}; this detector's "
                f"is {self.s.map_step_deg}, {self.s.map_reach_deg}, {n}"
            )
        arrays = {}
        for name in ("mean_i_n", "mean_j_n", "weight"):
            a = np.asarray(getattr(state, name), dtype=float)
            if a.shape != (n * n,) or not np.isfinite(a).all():
                finite = "" if np.isfinite(a).all() else ", not all finite"
                raise ValueError(f"map.{name}: {n * n} finite numbers expected, got {a.size}{finite}")
            arrays[name] = a.reshape(n, n)
        if (arrays["weight"] < 0).any():
            raise ValueError("map.weight: weights must be >= 0")
        self.mean[:, :, 0], self.mean[:, :, 1] = arrays["mean_i_n"], arrays["mean_j_n"]
        self.weight[:] = np.minimum(arrays["weight"], self.s.map_memory)
        self.frozen = self.weight >= freeze_weight
        return int(self.frozen.sum())

    def _cell(self, tilt: tuple[float, float]) -> tuple[int, int, float, float]:
        u = min(max((tilt[0] + self._origin) / self._step, 0.0), self._n - 1.000001)
        v = min(max((tilt[1] + self._origin) / self._step, 0.0), self._n - 1.000001)
        return int(u), int(v), u - int(u), v - int(v)

    def lookup(self, tilts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The learned lateral residual at each tilt (K, 2) → (K, 2), 0 where nothing was learned, and how much was
        learned there (K,): the nodes' weights, interpolated the same way."""
        n = self._n
        u = np.minimum(np.maximum((tilts + self._origin) / self._step, 0.0), n - 1.000001)  # np.clip, at a third of its cost
        ij = u.astype(int)
        f = u - ij
        fu, fv = f[:, 0], f[:, 1]
        gu, gv = 1 - fu, 1 - fv
        b00, b10, b01, b11 = gu * gv, fu * gv, gu * fv, fu * fv  # the nodes' shares: (i, j), (i+1, j), (i, j+1), (i+1, j+1)
        at = ij[:, 0] * n + ij[:, 1]  # node (i, j) in the grid's rows, flat (one index per corner, not two)
        t = self._table.reshape(n * n, 3)
        out: np.ndarray = b00[:, None] * t[at] + b10[:, None] * t[at + n]
        out += b01[:, None] * t[at + 1] + b11[:, None] * t[at + n + 1]
        return out[:, :2], out[:, 2]

    def learn(self, tilt: tuple[float, float], lateral_n: tuple[float, float]) -> None:
        i, j, fu, fv = self._cell(tilt)
        y = np.asarray(lateral_n)
        for di, dj, b in ((0, 0, (1 - fu) * (1 - fv)), (1, 0, fu * (1 - fv)), (0, 1, (1 - fu) * fv), (1, 1, fu * fv)):
            if b <= 0.0 or self.frozen[i + di, j + dj]:
                continue
            w = self.weight[i + di, j + dj] = min(self.weight[i + di, j + dj] + b, self.s.map_memory)
            self.mean[i + di, j + dj] += (b / w) * (y - self.mean[i + di, j + dj])


class _Rows:
    """The window's rows in one array (appended at the end, dropped from the front): read as an (K, width) view
    without building it from K tuples each test."""

    def __init__(self, width: int, capacity: int = 64) -> None:
        self._data = np.zeros((capacity, width))
        self._start = self._end = 0

    def __len__(self) -> int:
        return self._end - self._start

    def append(self, row: tuple[float, ...]) -> None:
        if self._end == len(self._data):
            live = self._data[self._start : self._end]
            if len(live) > len(self._data) // 2:
                self._data = np.concatenate([self._data, np.zeros_like(self._data)])
            self._data[: len(live)] = live.copy()
            self._start, self._end = 0, len(live)
        self._data[self._end] = row
        self._end += 1

    def popleft(self) -> None:
        self._start += 1

    def clear(self) -> None:
        self._start = self._end = 0

    def array(self) -> np.ndarray:
        """The rows (a view: valid until the next change)."""
        return self._data[self._start : self._end]


class FoulingDetector:
    def __init__(self, settings: DetectorSettings = DetectorSettings()) -> None:
        self.s = settings
        self.window: deque[LoadEstimate] = deque()
        self._rows = _Rows(_ROW_WIDTH)  # the window's estimates as numbers (``_row``)
        self.map = ResidualMap(settings)
        self.threshold = float(chdtri(2, settings.false_alarm))  # chi2.isf without scipy.stats's 0.9 s import
        self.findings: dict[int, Fault] = {}
        self._to_learn: deque[tuple[int, tuple[float, float], tuple[float, float]]] = deque()  # tested, not learned yet
        self._holes: deque[int] = deque()  # the stamps of the estimates left out (``leave_out``) within the window
        self._agree = 0
        self._last_best: int | None = None
        self._quiet_since: dict[int, int] = {}

    def reset(self) -> None:
        """Forget the window (not the map, nor the findings: a fouled duct stays fouled while the thruster is held)."""
        self.window.clear()
        self._rows.clear()
        self._to_learn.clear()
        self._holes.clear()
        self._agree = 0

    def unjudged(self, judged: bool = False) -> Scores:
        """The scores of an estimate not tested (nothing passes); ``judged`` True: a window too short yet."""
        zero = (0.0, 0.0, 0.0)
        return Scores(0.0, zero, self.threshold, (0.0, 0.0), zero, zero, None, *_NOTHING, judged=judged)

    def leave_out(self, est: LoadEstimate) -> None:
        """An estimate not to be judged (its own window held late ticks): a hole in the window, counted against it. The
        map may still learn it (with its acceleration gate): a pose first judged where it learned nothing would carry
        the model's whole error there."""
        self._holes.append(est.stamp_ns)
        self._learn(est, self.unjudged())

    def update(self, est: LoadEstimate) -> Scores:
        s = self.s
        self.window.append(est)
        self._rows.append(_row(est))
        while self.window[0].stamp_ns < est.stamp_ns - s.window_s * NS_PER_S:
            self.window.popleft()
            self._rows.popleft()
        while self._holes and self._holes[0] < self.window[0].stamp_ns:
            self._holes.popleft()
        window = list(self.window)
        if est.stamp_ns - window[0].stamp_ns < s.min_window_s * NS_PER_S:
            return self.unjudged(judged=True)
        if len(self._holes) > s.holes_max * (len(window) + len(self._holes)):
            return self.unjudged()  # too few estimates of the window left to judge it by
        scores = self._test(window)
        self._decide(est.stamp_ns, scores)
        self._learn(est, scores)
        return scores

    def _learn(self, est: LoadEstimate, sc: Scores) -> None:
        """The map learns an estimate ``learn_delay_s`` after its test if nothing was found or pending meanwhile: a load
        that catches raises the statistics within that time, and what it made of the estimates is then not learned."""
        s = self.s
        gated = math.isfinite(s.learn_gate)
        quiet = not gated or (max(sc.duct_score, *sc.leg_scores) < s.learn_gate * self.threshold and self._agree == 0)
        if self.findings or not quiet:
            self._to_learn.clear()
            return
        if est.accel_rad_s2 < s.map_accel_max_rad_s2:
            self._to_learn.append((est.stamp_ns, est.tilt_rad, est.lateral_n))
        while self._to_learn and self._to_learn[0][0] <= est.stamp_ns - s.learn_delay_s * NS_PER_S:
            _, tilt, lateral = self._to_learn.popleft()
            self.map.learn(tilt, lateral)

    def _weighted(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The window's rows (packed once per estimate, ``_row``), y_k = (thrust, lateral beyond the learned
        residual) and its weights 1/σ²: σ is the estimate's, grown with the tilt acceleration (the limiter's steps,
        a wrong inertia) and, where the map knows little, by the model's error there (up to 18 N lateral with the
        mismatch of 16.2); and the map's knowledge at each estimate's pose (its interpolated weight)."""
        s = self.s
        rows = self._rows.array()
        y = rows[:, 0:3].copy()
        learned, known = self.map.lookup(rows[:, 19:21])
        y[:, 1:] -= learned
        sig = np.hypot(np.maximum(rows[:, 3:6], s.sigma_floor_n), s.accel_sigma_n_s2 * rows[:, 6, None])
        unknown = s.map_unknown_sigma_n * np.minimum(np.maximum(1.0 - known / s.map_known, 0.0), 1.0)
        sig[:, 1:] = np.hypot(sig[:, 1:], unknown[:, None])
        return rows, y, 1.0 / sig**2, known

    def _test(self, window: list[LoadEstimate]) -> Scores:
        if self.s.change_detector:
            return self._test_change(window)
        s = self.s
        K = len(window)
        rows, y, wt, _ = self._weighted()
        v = rows[:, 7:10]  # (K, 3)
        G = rows[:, 10:19].reshape(K, 3, 3)  # (K, leg, (thrust, lateral i, lateral j))
        sign = np.tanh(v / s.sign_speed_mm_s)
        # every column the fits use, in one array (K, 3 channels, n + 6). The nuisance (n columns): the thrust's level,
        # and a step wherever it jumps between two estimates (the autopilot's throttle); a wrong mass and inertia
        # (``inertia_nuisance``: it moves every channel in proportion to A⁻¹·M·q̈); the lateral level for the legs (only
        # what follows a leg's speed is friction; a constant lateral load is the duct's test, its last two columns).
        # No thrust ramp: over a window a ramp looks like a leg's speed. Then each leg i's Coulomb and viscous columns
        # (n + 2i, n + 2i + 1).
        jumps = (np.nonzero(np.abs(np.diff(y[:, 0])) > s.thrust_jump_n)[0] + 1)[: s.thrust_jumps_max]
        inertia = rows[:, 21:24]
        with_model = s.inertia_nuisance and float(np.abs(inertia).max()) > 0.5
        n = 1 + len(jumps) + with_model + 2
        X = np.zeros((K, 3, n + 6))
        X[:, 0, 0] = 1.0
        for c, k in enumerate(jumps, 1):
            X[k:, 0, c] = 1.0
        if with_model:
            X[:, :, n - 3] = inertia
        X[:, 1, n - 2] = X[:, 2, n - 1] = 1.0
        for i in range(3):
            X[:, :, n + 2 * i] = G[:, i, :] * sign[:, i, None]
            X[:, :, n + 2 * i + 1] = G[:, i, :] * (v[:, i] / s.speed_ref_mm_s)[:, None]

        base = list(range(n))
        reversed_ = [hi > 0.5 and lo < -0.5 for hi, lo in zip(sign.max(axis=0).tolist(), sign.min(axis=0).tolist(), strict=True)]
        # a leg that did not reverse (``reversal_for_coulomb``): its Coulomb force is a constant one, which three force
        # sensors cannot tell from a change of thrust and lateral load (a throttle step at a pose the map hardly knows,
        # where the lateral channels weigh little, was taken for 128 N of Coulomb friction on a leg sliding one way)
        coulomb = [not s.reversal_for_coulomb or reversed_[i] for i in range(3)]
        subsets = [[*base, n + 2 * i, n + 2 * i + 1] if coulomb[i] else [*base, n + 2 * i + 1] for i in range(3)]
        fits = _fits(X, wt, y, [*subsets, base])
        z, theta = [0.0, 0.0, 0.0, 0.0], [np.zeros(2)] * 4
        moving, friction_force, rss = [False, False, False], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
        speed_rms = [math.sqrt(float((v[:, i] * v[:, i]).sum()) / K) for i in range(3)]
        for i in range(3):
            th, cov, rss[i] = fits[i]
            if coulomb[i]:
                th, cov = th[n:], cov[n:, n:]
            else:
                th, cov = np.array([0.0, th[n]]), np.diag([1.0, 1.0]) * cov[n, n]
                cov[0, 0] = 1e12
            # tested while its speed varies over the window: a friction at a constant speed is a constant force, which
            # three force sensors cannot tell from a change of thrust and lateral load (issue 25: the demo's legs at a
            # steady 19 mm/s fitted as 1900 N·s/m)
            spread = float(v[:, i].std()) if s.moving_by_spread else speed_rms[i]
            moving[i] = spread >= s.moving_mm_s
            force = th[0] * sign[:, i] + th[1] * v[:, i] / s.speed_ref_mm_s
            if moving[i] and float((force * v[:, i]).sum()) > 0.0:  # friction takes energy: a fit that gives it is not friction
                z[i] = _beyond(th, cov, s.friction_tolerance_n)
            theta[i] = th
            friction_force[i] = math.sqrt(float((force * force).sum()) / K)
        th, cov, _ = fits[DUCT]
        z[DUCT] = _beyond(th[n - 2 :], cov[n - 2 :, n - 2 :], s.tolerance_n)
        theta[DUCT] = th[n - 2 :]
        # a leg whose force follows its speed is that leg's friction; a lateral load beyond the tolerance without
        # one is the duct's (a leg sliding one way all window long makes a constant lateral load too: ``_decide``)
        legs = [i for i in range(3) if z[i] > self.threshold]
        if legs:
            # a rope that catches inside the window is a step of the lateral load, which a leg's friction fit takes
            # in part: a leg is the explanation only if it fits better than a lateral load that steps at some time
            # in the window. That fit has the thrust's level but not its steps: with them, a friction's onset (a
            # force step on one leg) is a thrust step plus a lateral step (tried: 30 N Coulomb on leg 1 then came
            # 0.83 s late, first as the duct's). So a window with a throttle step keeps its leg findings.
            level = X[:, :, [0, *([n - 3] if with_model else []), n - 2, n - 1]]  # the thrust's and the lateral levels
            q = level.shape[2]
            steps = range(2, K - 1, 2)
            caught = np.zeros((K, 3, 2 * len(steps)))  # a lateral step at k (two columns, i and j) for each k
            for c, k in enumerate(steps):
                caught[k:, 1, 2 * c] = caught[k:, 2, 2 * c + 1] = 1.0
            ropes = [[*range(q), q + 2 * c, q + 2 * c + 1] for c in range(len(steps))]
            fitted = _fits(np.concatenate([level, caught], axis=2), wt, y, ropes) if ropes else []
            rope = min((f[2] for f in fitted), default=math.inf)
            legs = [i for i in legs if rss[i] < rope]
        best: int | None = None
        if legs:
            best = max(legs, key=lambda i: z[i])
        elif z[DUCT] > self.threshold:
            best = DUCT
        return Scores(
            z[DUCT],
            (z[0], z[1], z[2]),
            self.threshold,
            (float(theta[DUCT][0]), float(theta[DUCT][1])),
            (float(theta[0][0]), float(theta[1][0]), float(theta[2][0])),
            tuple(float(theta[i][1] / (s.speed_ref_mm_s * 1e-3)) for i in range(3)),  # type: ignore[arg-type]
            best,
            (reversed_[0], reversed_[1], reversed_[2]),
            (friction_force[0], friction_force[1], friction_force[2]),
            (speed_rms[0], speed_rms[1], speed_rms[2]),
            (moving[0], moving[1], moving[2]),
        )

    def _test_change(self, window: list[LoadEstimate]) -> Scores:
        s = self.s
        K = len(window)
        rows, y, w, known = self._weighted()
        v = rows[:, 7:10]  # (K, leg)
        G = rows[:, 10:19].reshape(K, 3, 3)  # (K, leg, (thrust, lateral i, lateral j)) per N on that leg
        eye = np.broadcast_to(np.eye(3), (K, 3, 3))  # (K, channel, column)
        # the reference: the three channels' levels, a wrong mass and inertia (A⁻¹·M·q̈ times a scale) and the
        # throttle's steps; every explanation is a change of it at some estimate k0 of the window
        columns = [eye]
        inertia = rows[:, 21:24]
        if float(np.abs(inertia).max()) > 0.5:
            columns.append(inertia[:, :, None])
        for k in _throttle_steps(y, inertia, w, s)[: s.thrust_jumps_max]:
            columns.append(np.stack([(np.arange(K) >= k).astype(float), np.zeros(K), np.zeros(K)], 1)[:, :, None])
        X = np.concatenate(columns, axis=2)
        p = X.shape[2]
        P = np.linalg.inv(np.einsum("kcp,kc,kcq->pq", X, w, X) + 1e-9 * np.eye(p))
        theta = P @ np.einsum("kcp,kc,kc->p", X, w, y)
        r = y - np.einsum("kcp,p->kc", X, theta)
        rss0 = float((w * r * r).sum())
        t_s = np.array([(e.stamp_ns - window[0].stamp_ns) / NS_PER_S for e in window])
        first = int(np.searchsorted(t_s, s.before_s))  # the lateral load's change: with a reference before it
        last = int(np.searchsorted(t_s, t_s[-1] - s.after_s, side="right")) - 1

        def change(Z: np.ndarray, lo: int) -> _Change | None:
            return _change(Z, w, X, P, r, rss0, 3 * K - p, lo, last)

        # the duct: the lateral load steps at k0 (a rope catching), or with the thrust (``free``: a step of all three
        # channels, the most any change explains); or its level lies beyond the learned residual (a load that came earlier)
        rope, free = change(eye[:, :, 1:], first), change(eye, first)
        scale0 = max(1.0, rss0 / max(1, 3 * K - p))
        z_duct = _beyond(theta[1:3], P[1:3, 1:3] * scale0, s.tolerance_n)
        lateral = theta[1:3]
        free_explains = rope_explains = 0.0
        if free is not None and rope is not None:
            j = int(np.argmax(free.delta))
            free_explains = float(free.delta[j] / free.scale[j])
            rope_explains = float((rope.delta / rope.scale).max())
            step = _beyond(free.phi[j, 1:3], np.linalg.inv(free.S[j])[1:3, 1:3] * free.scale[j], s.tolerance_n)
            if step > z_duct:
                z_duct, lateral = step, free.phi[j, 1:3]
        # leg i: from k0 on, a force on it that follows its speed, c·tanh(L̇/v₀) (Coulomb) or b·L̇ (viscous), through its
        # column: it moves the thrust too, which a rope does not, and it must explain the window about as well as the
        # free step (a rope plus a throttle step) does
        sign = np.tanh(v / s.sign_speed_mm_s)
        # the lateral model error a change at k0 may show: the map's ignorance over the window, and a floor
        ignorance = np.clip(1.0 - known / s.map_known, 0.0, 1.0)
        step_sigma = np.hypot(s.step_sigma_n, s.map_unknown_sigma_n * np.maximum.accumulate(ignorance[::-1])[::-1])
        speed2 = (v * v)[::-1].cumsum(0)[::-1] / (K - np.arange(K))[:, None]  # mean square speed from k0 on
        z_legs, coulomb, viscous, force_rms = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
        candidates: list[tuple[float, int]] = []
        shapes = np.concatenate([sign, v / s.speed_ref_mm_s], axis=1)  # (K, 6): Coulomb legs 0-2, viscous legs 0-2
        Z = G[:, [0, 1, 2, 0, 1, 2], :].transpose(0, 2, 1) * shapes[:, None, :]  # (K, channel, 6)
        legs = _single_changes(Z, w, X, P, r, rss0, 3 * K - p, last)
        if legs is not None:
            k0s, A, S, phi, delta, scale = legs
            ok = (speed2[k0s][:, [0, 1, 2, 0, 1, 2]] >= s.moving_mm_s**2) & (S > 1e-3 * A)
            for h in range(6):
                i = h % 3
                if not ok[:, h].any():
                    continue
                j = int(np.argmax(np.where(ok[:, h], delta[:, h], -np.inf)))
                f = float(phi[j, h])
                if h < 3:
                    coulomb[i] = f
                else:
                    viscous[i] = f / (s.speed_ref_mm_s * 1e-3)
                if f <= s.friction_tolerance_n:  # within the tolerance, or it gives the leg energy: not friction
                    continue
                explains = float(delta[j, h] / scale[j, h])
                if free_explains - explains > s.margin or explains <= rope_explains:
                    continue  # a rope, with or without a throttle step, explains the window better
                z = (f - s.friction_tolerance_n) ** 2 * float(S[j, h]) / float(scale[j, h])
                if z > s.learn_gate * self.threshold:
                    # a throttle step moves the thrust alone, and where the map knows little (or the pose jumps) the
                    # lateral load moves with the model's error there: the leg must explain the window better than a
                    # thrust step with a lateral step of that size (``_versus_throttle``)
                    after = (np.arange(K) >= k0s[j]).astype(float)
                    lead = _versus_throttle(X, w, y, Z[:, :, h] * after[:, None], after, step_sigma[k0s[j]])
                    if lead / float(scale[j, h]) < s.margin:
                        continue
                if z > z_legs[i]:
                    z_legs[i] = z
                    force_rms[i] = float(np.sqrt(((f * shapes[k0s[j] :, h]) ** 2).mean()))
                candidates.append((explains if z > self.threshold else -math.inf, i))
        passing = [c for c in candidates if math.isfinite(c[0])]
        best: int | None = max(passing)[1] if passing else (DUCT if z_duct > self.threshold else None)
        rms = np.sqrt((v * v).mean(axis=0))
        return Scores(
            z_duct,
            (z_legs[0], z_legs[1], z_legs[2]),
            self.threshold,
            (float(lateral[0]), float(lateral[1])),
            (coulomb[0], coulomb[1], coulomb[2]),
            (viscous[0], viscous[1], viscous[2]),
            best,
            tuple(bool(sign[:, i].max() > 0.5 and sign[:, i].min() < -0.5) for i in range(3)),  # type: ignore[arg-type]
            (force_rms[0], force_rms[1], force_rms[2]),
            (float(rms[0]), float(rms[1]), float(rms[2])),
            tuple(bool(x >= s.moving_mm_s) for x in rms),  # type: ignore[arg-type]
        )

    def _decide(self, now_ns: int, sc: Scores) -> None:
        s = self.s
        if sc.best is not None and sc.best == self._last_best:
            self._agree += 1
        else:
            self._agree = 1 if sc.best is not None else 0
        self._last_best = sc.best
        confirmed = sc.best is not None and self._agree >= s.confirm
        legs = [h for h in self.findings if h != DUCT]
        if confirmed and sc.best is not None and sc.best != DUCT and not legs:
            # one leg at a time (a leg that sticks jerks the platform, and the others' forces follow their speeds);
            # its friction made the lateral load a duct finding may have been raised for: that one is withdrawn
            self.findings.pop(DUCT, None)
            self._quiet_since.pop(DUCT, None)
            self.findings[sc.best] = _finding(sc.best, sc)
        elif confirmed and sc.best == DUCT and not self.findings:
            self.findings[DUCT] = _finding(DUCT, sc)
        all_z = (*sc.leg_scores, sc.duct_score)
        for h in list(self.findings):
            # a leg's friction shows only when it reverses: quiet counts then (a stopped leg proves nothing)
            if all_z[h] < 0.5 * self.threshold and (h == DUCT or sc.reversed[h]):
                since = self._quiet_since.setdefault(h, now_ns)
                if now_ns - since >= s.clear_s * NS_PER_S:
                    del self.findings[h]
                    del self._quiet_since[h]
            else:
                self._quiet_since.pop(h, None)

    def faults(self) -> tuple[Fault, ...]:
        return tuple(self.findings[h] for h in sorted(self.findings))


@dataclass(frozen=True)
class _Change:
    """The fits of one explanation, a change of the reference from each estimate k0 on: per k0 (``k0s``), its
    parameters φ, their information S (the inverse covariance before ``scale``), the weighted residual it removes
    (``delta``) and the window's own residual scale with it."""

    k0s: np.ndarray
    A: np.ndarray  # Z'WZ from k0 on, before the reference is taken out
    S: np.ndarray
    phi: np.ndarray
    delta: np.ndarray
    scale: np.ndarray


def _change(
    Z: np.ndarray, w: np.ndarray, X: np.ndarray, P: np.ndarray, r: np.ndarray, rss0: float, dof: int, lo: int, hi: int
) -> _Change | None:
    """Add the columns Z (K, 3, q) from k0 on to the reference X (fit P = (X'WX)⁻¹, residual r), for every k0 in
    [lo, hi] at once (sums from k0 to the end, a partitioned least squares): the generalized likelihood ratio of a
    change at k0."""
    if hi < lo:
        return None
    q = Z.shape[2]
    A = np.einsum("kcp,kc,kcq->kpq", Z, w, Z)[::-1].cumsum(0)[::-1][lo : hi + 1]
    B = np.einsum("kcp,kc,kcq->kpq", Z, w, X)[::-1].cumsum(0)[::-1][lo : hi + 1]
    b = np.einsum("kcp,kc,kc->kp", Z, w, r)[::-1].cumsum(0)[::-1][lo : hi + 1]
    S = A - B @ P @ B.transpose(0, 2, 1) + 1e-9 * np.eye(q)
    phi = np.linalg.solve(S, b[:, :, None])[:, :, 0]
    delta = (b * phi).sum(axis=1)
    scale = np.maximum(1.0, (rss0 - delta) / max(1, dof - q))
    return _Change(np.arange(lo, hi + 1), A, S, phi, delta, scale)


def _single_changes(
    Z: np.ndarray, w: np.ndarray, X: np.ndarray, P: np.ndarray, r: np.ndarray, rss0: float, dof: int, hi: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """``_change`` for m explanations of one column each (Z: (K, 3, m)), each alone, every k0 in [0, hi]: (k0s, A, S,
    φ, delta, scale), each (k0, m) but k0s."""
    if hi < 0:
        return None
    A = np.einsum("kcm,kc->km", Z * Z, w)[::-1].cumsum(0)[::-1][: hi + 1]
    B = np.einsum("kcm,kc,kcp->kmp", Z, w, X)[::-1].cumsum(0)[::-1][: hi + 1]
    b = np.einsum("kcm,kc->km", Z, w * r)[::-1].cumsum(0)[::-1][: hi + 1]
    S = A - np.einsum("kmp,pq,kmq->km", B, P, B) + 1e-9
    phi = b / S
    delta = b * phi
    scale = np.maximum(1.0, (rss0 - delta) / max(1, dof - 1))
    return np.arange(hi + 1), A, S, phi, delta, scale


def _versus_throttle(X: np.ndarray, w: np.ndarray, y: np.ndarray, z: np.ndarray, after: np.ndarray, sigma_n: float) -> float:
    """How much better (weighted residual) a leg's force z (K, 3) from the change on explains the window than a thrust
    step does, each beside a lateral step at the change with a prior σ of ``sigma_n`` (the model's error that a change
    of pose can show)."""
    K = len(y)
    zeros = np.zeros(K)
    lateral = [np.stack([zeros, after, zeros], 1), np.stack([zeros, zeros, after], 1)]
    rss = []
    for first in (np.stack([after, zeros, zeros], 1), z):
        M = np.concatenate([X, np.stack([first, *lateral], axis=2)], axis=2)
        n = M.shape[2]
        prior = np.zeros(n)
        prior[-2:] = 1.0 / sigma_n**2
        th = np.linalg.solve(
            np.einsum("kcp,kc,kcq->pq", M, w, M) + np.diag(prior) + 1e-9 * np.eye(n), np.einsum("kcp,kc,kc->p", M, w, y)
        )
        res = y - np.einsum("kcp,p->kc", M, th)
        rss.append(float((w * res * res).sum() + (prior * th * th).sum()))
    return rss[0] - rss[1]


def _throttle_steps(y: np.ndarray, inertia: np.ndarray, w: np.ndarray, s: DetectorSettings) -> list[int]:
    """The estimates where the thrust jumps (``thrust_jump_n``) while the lateral load moves less than
    ``throttle_share`` of it: the autopilot's throttle, not a load (a force on one leg moves the lateral estimate by
    about half as much as the thrust's). The lateral load is judged less what a wrong inertia makes of it (fitted)."""
    jumps = (np.nonzero(np.abs(np.diff(y[:, 0])) > s.thrust_jump_n)[0] + 1).tolist()
    if not jumps:
        return []
    lat, m = y[:, 1:] - (w[:, 1:] * y[:, 1:]).sum(0) / w[:, 1:].sum(0), inertia[:, 1:]
    eps = float((w[:, 1:] * lat * m).sum() / max((w[:, 1:] * m * m).sum(), 1e-9))
    y = np.concatenate([y[:, :1], y[:, 1:] - eps * m], axis=1)
    steps: list[int] = []
    while jumps:
        a = b = jumps.pop(0)
        while jumps and jumps[0] <= b + 1:
            b = jumps.pop(0)
        d = y[b : b + 3].mean(axis=0) - y[max(0, a - 3) : a].mean(axis=0)
        if math.hypot(d[1], d[2]) <= s.throttle_share * abs(d[0]):
            steps.extend(range(a, b + 1))
    return steps


def _fits(X: np.ndarray, w: np.ndarray, y: np.ndarray, subsets: list[list[int]]) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """Weighted least squares of y (K, 3) on each subset of the columns of X (K, 3, p), with a ridge of 1e-9, in one
    batch (the subsets' normal equations padded to one size, solved together): each fit's θ, its covariance (scaled by
    the window's own residual, when that is larger than the σ say) and its weighted residual."""
    K = len(y)
    weighted = X * w[:, :, None]  # the same products as one three-operand einsum, at half its cost
    gram = np.einsum("kcp,kcq->pq", weighted, X)
    moment = np.einsum("kcp,kc,kc->p", X, w, y)
    m, size, P = len(subsets), max(len(c) for c in subsets), X.shape[2]
    index = np.full((m, size), P)  # each fit's columns, padded with P: a column of zeros, then dropped
    for f, columns in enumerate(subsets):
        index[f, : len(columns)] = columns
    valid = index < P
    padded = np.zeros((P + 1, P + 1))
    padded[:P, :P] = gram
    eye = np.eye(size)
    # each fit's normal equations with the ridge, the identity beyond its size
    normal = np.where(valid[:, :, None] & valid[:, None, :], padded[index[:, :, None], index[:, None, :]] + 1e-9 * eye, eye)
    theta = np.linalg.solve(normal, np.append(moment, 0.0)[index][:, :, None])[:, :, 0]
    inverse = np.linalg.inv(normal)
    spread = np.zeros((m, P + 1))  # each fit's θ over all the columns of X
    spread[np.arange(m)[:, None], index] = theta
    r = y[None] - np.einsum("kcp,fp->fkc", X, np.ascontiguousarray(spread[:, :P]))
    rss = (w[None] * r * r).sum(axis=(1, 2))
    out = []
    for f, columns in enumerate(subsets):
        p = len(columns)
        scale = max(1.0, float(rss[f]) / max(1, 3 * K - p))
        out.append((theta[f, :p], inverse[f, :p, :p] * scale, float(rss[f])))
    return out


_ROW_WIDTH = 24  # the numbers of a ``_row``


def _row(e: LoadEstimate) -> tuple[float, ...]:
    """(T, f_i, f_j, their σ, |tilt accel|, L̇ ×3, per leg (thrust, lateral i, lateral j) per N ×3, α, β, A⁻¹·M·q̈ ×3)."""
    return (
        e.thrust_n,
        *e.lateral_n,
        e.thrust_sigma_n,
        *e.lateral_sigma_n,
        e.accel_rad_s2,
        *e.leg_rate_mm_s,
        *(x for i in range(3) for x in (e.thrust_per_leg[i], *e.lateral_per_leg[i])),
        *e.tilt_rad,
        *e.inertia_n,
    )


def _beyond(theta: np.ndarray, cov: np.ndarray, tolerance: float) -> float:
    """The chi-square distance of θ from the ball of radius ``tolerance`` (0 inside), in cov's metric: the
    distance to the ball's nearest point along θ."""
    norm = float(np.hypot(theta[0], theta[1]))
    if norm <= tolerance:
        return 0.0
    d = theta * (1.0 - tolerance / norm)
    try:
        return float(d @ np.linalg.solve(cov, d))
    except np.linalg.LinAlgError:
        return 0.0


def _finding(h: int, sc: Scores) -> Fault:
    if h == DUCT:
        f = sc.lateral_n
        return Fault(FaultKind.DUCT_FOULING, None, f"lateral {math.hypot(*f):.0f} N (i {f[0]:.0f}, j {f[1]:.0f})")
    return Fault(FaultKind.LEG_FRICTION, h, f"leg {h + 1}: {sc.friction_force_n[h]:.0f} N at {sc.speed_mm_s[h]:.0f} mm/s")


REFERENCE_WEIGHT = 10.0  # a commissioned node that learned this many samples is frozen (the rest learn online)


def monitor_settings(cfg: Config) -> DetectorSettings:
    """The detector's settings in the service (``LoadMonitor``'s default)."""
    return DetectorSettings(tolerance_n=cfg.control.fouling_tolerance_n)


# an estimate whose window held a late interval between two samples (``load_estimator.LATE_PERIODS``: a late tick,
# samples dropped on the way to the monitor's process), or began less than this after one, is not tested: a hole in
# the detector's window (``DetectorSettings.holes_max``), counted. The tick after a late one moves the platform by what
# the held command left undone, a jerk that the 0.1 s quadratic fit does not follow
LATE_SETTLE_NS = 0
TARE_ESTIMATES = 25  # 0.5 s at 50 Hz
TARE_MAX_RATE_MM_S = 5.0


@dataclass(frozen=True)
class TareResult:
    done: bool
    reason: str  # why it failed ("moving", "not_active"), "" when done
    force_zero_n: tuple[float, float, float]  # the offsets now subtracted from the legs' measured forces
    thrust_before_n: float | None  # the thrust read before the zero (what the model got wrong at rest); None: no estimate


class LoadMonitor:
    """The estimator and the detector behind one interface for the service loop: ``push`` every tick (a few µs);
    while it says there is work, ``step`` does one half of it per tick (outside the tick's work): the estimate
    (about 0.7 ms, the model), then the detector's test (about 0.45 ms) and the record. ``findings`` go into the
    next tick."""

    def __init__(self, cfg: Config, settings: DetectorSettings | None = None, reference: ResidualMapState | None = None) -> None:
        """``reference``: a commissioned residual map (issue 25.3), frozen where it learned ``REFERENCE_WEIGHT``
        samples; the rest of the tilt plane learns online as without it. ValueError if it does not fit the grid."""
        self.estimator = LoadEstimator(cfg)
        self.detector = FoulingDetector(settings or monitor_settings(cfg))
        self.reference_nodes = 0 if reference is None else self.detector.map.load(reference, REFERENCE_WEIGHT)
        self.due = False
        self._estimate: LoadEstimate | None = None  # made, not tested yet
        self._tare: list[LoadEstimate] | None = None  # a tare in progress: its estimates so far
        self.tare_result: TareResult | None = None  # the last tare's outcome, until ``take_tare_result``
        self.left_out = 0  # estimates not tested: their window, or the detector's, held late ticks (``LATE_SETTLE_NS``)
        self.late_settle_ns = LATE_SETTLE_NS

    def tare(self) -> None:
        """Zero the force readings over the next ``TARE_ESTIMATES`` estimates (at rest in the water, the propeller
        stopped: thrust 0, the duct free); a leg moving faster than ``TARE_MAX_RATE_MM_S`` fails it."""
        self._tare = []

    def take_tare_result(self) -> TareResult | None:
        result, self.tare_result = self.tare_result, None
        return result

    def _fail_tare(self, reason: str, thrust_n: float | None) -> None:
        self._tare = None
        z = self.estimator.force_zero_n
        self.tare_result = TareResult(False, reason, (float(z[0]), float(z[1]), float(z[2])), thrust_n)

    def _tare_with(self, est: LoadEstimate) -> bool:
        """One estimate of a tare in progress; True when it completed the tare (the detector must not test it)."""
        assert self._tare is not None
        if max(abs(v) for v in est.leg_rate_mm_s) > TARE_MAX_RATE_MM_S:
            self._fail_tare("moving", est.thrust_n)
            return False
        self._tare.append(est)
        if len(self._tare) < TARE_ESTIMATES:
            return False
        before = float(np.mean([e.thrust_n for e in self._tare]))
        offsets = self.estimator.zero_from(self._tare)
        self._tare = None
        # what the detector holds was read with the old zero: its window and its learned map start again (a
        # commissioned reference too: it was recorded with the readings untared)
        self.detector.reset()
        self.detector.map = ResidualMap(self.detector.s)
        self.reference_nodes = 0
        self.tare_result = TareResult(True, "", offsets, before)
        return True

    def push(self, now_ns: int, status: TickStatus) -> bool:
        """The tick's FK pose and measured forces, while active (else the window starts again); True: ``step``."""
        e, f = status.estimate, status.forces_n
        if status.state != ServiceState.ACTIVE or e is None or f is None:
            if self.estimator.samples:
                self.estimator.reset()
                self.detector.reset()
            self.due, self._estimate = False, None
            if self._tare is not None:  # a tare is made while active, at rest: never later, when it may not be
                self._fail_tare("not_active", None)
            return False
        if self.estimator.push(now_ns, math.radians(e.alpha_deg), math.radians(e.beta_deg), e.p_mm[2], f):
            self.due = True
        return self.due or self._estimate is not None

    def step(self) -> LoadsRecord | None:
        """One half of the work: the test of the estimate made, with its record, else the estimate if one is due (an
        estimate made is tested before the next is made: halves put off for want of slack still make records)."""
        est, self._estimate = self._estimate, None
        if est is None:
            if self.due:
                self.due = False
                self._estimate = self.estimator.estimate()
            return None
        if self._tare is not None and self._tare_with(est):
            return None
        if est.since_late_ns >= self.estimator.window_ns + self.late_settle_ns:
            sc = self.detector.update(est)
        else:
            self.detector.leave_out(est)
            sc = self.detector.unjudged()
        self.left_out += not sc.judged
        return LoadsRecord(
            est.stamp_ns,
            est.thrust_n,
            est.thrust_sigma_n,
            est.lateral_n,
            est.lateral_sigma_n,
            est.measured_n,
            est.predicted_n,
            est.leg_rate_mm_s,
            sc.duct_score,
            sc.leg_scores,
            sc.threshold,
            sc.friction_n,
            sc.viscous_nsm,
            self.findings,
            sc.judged,
            self.left_out,
        )

    @property
    def pending(self) -> bool:
        """An estimate was made and waits for its test (the last ``step`` was the estimate's half)."""
        return self._estimate is not None

    @property
    def findings(self) -> tuple[Fault, ...]:
        return self.detector.faults()
