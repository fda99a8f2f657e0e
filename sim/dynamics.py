"""How a UAV's horizontal velocity follows the commanded one: the vehicle response model.

The policy's action sets a *commanded* velocity u_t = v (cos θ, sin θ) each step (Sec. 3.2.2,
`sim.kinematics`). The paper's world model flies it exactly (`ideal`: the velocity is reached
within the step, under a_max on the commanded speed). A real autopilot answers late and
smoothly; this model gives the *flown* velocity w_t, in the field frame, per UAV, over one
step δt (all vectors 2-D, |·| the Euclidean norm):

Dead time   τ_d = (n + f) δt, n whole steps, 0 <= f < 1; the command that reaches the
            controller during step t is the step-mean of the delayed zero-order-hold command,
                r_t = K [(1 − f) u_{t−n} + f u_{t−n−1}]
            (commands before the first one are 0: the vehicle hovered).
Speed gain  K, the steady-state ratio of flown to commanded velocity: PX4 SIH settles
            10–20 % short of its setpoint over the seconds a policy holds one (the slow
            integral of its velocity loop), at every speed, which a limit cannot represent.
Lag         first order, time constant τ (exact for a command held over the step):
                α = 1 − exp(−δt / τ)        (α = 1 for τ = 0)
                a*_t = α (r_t − w_{t−1}) / δt
            second order (`lag_order = 2`): two such lags in cascade (critically damped,
            both τ); the first stage filters the command, m_t = m_{t−1} + α (r_t − m_{t−1}),
            and the second follows m_t in place of r_t.
Jerk limit  a_t = a_{t−1} + clip(a*_t − a_{t−1}, j_max δt)     (clip(x, c) = x · min(1, c/|x|))
Accel limit a_t ← clip(a_t, a_max)
Speed limit w_t = clip(w_{t−1} + a_t δt, v_max); a_t ← (w_t − w_{t−1}) / δt is what the next
            step's jerk limit starts from.

An infinite limit is no limit. With τ_d = 0, τ = 0, K = 1 and no limits, w_t = u_t: the ideal
response, which the env nevertheless steps through `sim.kinematics.advance` unchanged so that
it stays bit-for-bit the paper's model (and as fast). Note that `a_max` here is the
vehicle's, not the policy's `flight.max_accel_mps2`, which scales the action into the
commanded speed.

State per UAV (`VehicleState`): w, a, the first lag stage m, and the last n + 2 commands.
Functions are pure and run on numpy arrays (one vehicle, e.g. the mock) or torch tensors
(batches [E, K]), like the rest of `sim`. The fitted presets live in `PRESETS`.

Domain randomisation (training a policy that copes with the real vehicle, not only the fit):
`sample_dynamics` draws a `SampledDynamics`, whose parameters are arrays over the leading
axes [E, K] (one vehicle per UAV of every copy), each uniform around the preset's p,
    p_ek = p (1 + s_p (2 u_ek − 1)),   u_ek ~ U[0, 1)   so p_ek ∈ [p (1 − s_p), p (1 + s_p)),
and `respond` flies each UAV with its own: the dead time becomes a per-UAV gather into the
command history (n_ek = ⌊τ_d,ek / δt⌋, f_ek = τ_d,ek / δt − n_ek), whose length comes from the
largest dead time the spread allows, n_max + 2 with n_max = ⌊τ_d (1 + s_τd) / δt⌋. A parameter
that is 0 or infinite in the preset (PX4's dead time, a limit the fit left out) has nothing
to scale and stays the preset's scalar. With every s_p = 0 the per-UAV path computes exactly
what the scalar `Dynamics` path computes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np
import torch

from sim.arrays import namespace

ModelName = Literal["ideal", "px4", "ardupilot", "custom"]
MODELS: tuple[str, ...] = ("ideal", "px4", "ardupilot", "custom")


@dataclass(frozen=True)
class Dynamics:
    """The response model and its parameters (SI units in the names; inf = no limit)."""

    model: ModelName = "ideal"
    dead_time_s: float = 0.0
    time_constant_s: float = 0.0
    lag_order: int = 1
    accel_max_mps2: float = math.inf
    jerk_max_mps3: float = math.inf
    speed_max_mps: float = math.inf
    speed_gain: float = 1.0

    @property
    def is_ideal(self) -> bool:
        return self.model == "ideal"

    def history_steps(self, step_s: float) -> int:
        """How many past commands the dead time needs: n + 2 (the newest is index 0)."""
        return int(math.floor(self.dead_time_s / step_s + 1e-9)) + 2


IDEAL = Dynamics()

PARAMETERS: tuple[str, ...] = (
    "dead_time_s", "time_constant_s", "lag_order", "accel_max_mps2", "jerk_max_mps3", "speed_max_mps", "speed_gain",
)
"""The parameter fields of `Dynamics`, in the order the `[dynamics]` table writes them."""

PRESETS: dict[str, Dynamics] = {
    "ideal": IDEAL,
    # Fitted by `fleet.replay.calibrate.calibrate_log` on ../shared/data/sitl/ (three vehicles
    # each, GLOBAL_POSITION_INT velocities at 20 Hz against the logged setpoints). A limit the
    # flights did not identify (it moved no residual) is left out: PX4's acceleration limit,
    # ArduCopter's jerk limit. PX4 (SIH): RMS 0.565 m/s (ideal 2.457); K = 0.91 ± 0.02 is its
    # cruise below the setpoint (without K the fit stretched τ to 1.38 s, RMS 0.89). ArduCopter:
    # RMS 0.692 m/s (ideal 4.663); a_max matches WPNAV_ACCEL's default of 2.5 m/s².
    "px4": Dynamics("px4", dead_time_s=0.0, time_constant_s=1.149, lag_order=1, jerk_max_mps3=25.48,
                    speed_gain=0.909),
    "ardupilot": Dynamics("ardupilot", dead_time_s=0.2, time_constant_s=0.376, lag_order=1, accel_max_mps2=2.336,
                          speed_gain=0.979),
}


def preset(name: str) -> Dynamics:
    """The named model with its parameters ('ideal', 'px4', 'ardupilot')."""
    return PRESETS[name]


def custom(**parameters: float) -> Dynamics:
    """A `custom` model: the ideal response with the given parameters changed."""
    return replace(IDEAL, model="custom", **parameters)


PerUav = Any
"""A parameter of `SampledDynamics`: a float (the same for every UAV) or a float64 array
(numpy or torch) broadcastable to the leading axes [E, K]."""


@dataclass(frozen=True)
class Spread:
    """Relative half-widths s_p of the uniform draws around a preset's parameters.

    Defaults, for `--dynamics-spread 0.3` (`Spread.of`):
    - dead time and time constant ±30 %: SITL has no radio link or companion computer in
      the loop, and a real airframe's lag follows its mass, battery and tuning, so these are
      the parameters least likely to carry over from the SITL fit; the fit itself moves τ by
      tens of percent (PX4's went from 1.15 s to 1.38 s when K was left out);
    - speed gain ±5 %: K is well identified (PX4 0.91 ± 0.02 over three vehicles); ±5 % is
      more than twice that scatter, and a wider range would teach the policy to distrust the
      speed it commands;
    - limits (a_max, j_max, v_max) ±20 %: they are tuning parameters set per airframe
      (ArduCopter WPNAV_ACCEL, libraries/AC_WPNav/AC_WPNav.cpp; PX4 MPC_ACC_HOR and
      MPC_JERK_AUTO, src/modules/mc_pos_control); ±20 % covers ArduCopter's default 2.5 m/s²
      beside the fitted 2.34 and a moderately retuned copter.
    The PX4 preset's dead time is 0 (the fit found none) and it has no a_max, so its draws
    vary τ, K and j_max only.
    """

    dead_time: float = 0.3
    time_constant: float = 0.3
    speed_gain: float = 0.05
    limits: float = 0.2

    @classmethod
    def of(cls, lag: float) -> Spread:
        """The default proportions for a lag/latency spread `lag` = s: s on τ_d and τ,
        s/6 on K, 2s/3 on the limits (s = 0.3 gives the defaults)."""
        if not 0.0 <= lag < 1.0:
            raise ValueError(f"dynamics spread must be in [0, 1), got {lag}")
        return cls(dead_time=lag, time_constant=lag, speed_gain=lag / 6.0, limits=2.0 * lag / 3.0)


@dataclass(frozen=True)
class SampledDynamics:
    """A response model whose parameters may differ per UAV (`PerUav`); the field names are
    `Dynamics`'s, so `respond` reads either. `dead_time_max_s` bounds every dead time: it
    fixes the command history's length, the same for every copy and every draw."""

    model: ModelName
    lag_order: int
    dead_time_s: PerUav
    time_constant_s: PerUav
    accel_max_mps2: PerUav
    jerk_max_mps3: PerUav
    speed_max_mps: PerUav
    speed_gain: PerUav
    dead_time_max_s: float

    @property
    def is_ideal(self) -> bool:
        return False

    def history_steps(self, step_s: float) -> int:
        """n_max + 2 past commands, for the longest dead time the draw allows."""
        return int(math.floor(self.dead_time_max_s / step_s + 1e-9)) + 2


def sample_dynamics(
    dynamics: Dynamics, spread: Spread, shape: tuple[int, ...], generator: torch.Generator,
) -> SampledDynamics:
    """Parameters for `shape` vehicles (e.g. (E, K)), each p_ek = p (1 + s_p (2u − 1)) with
    u ~ U[0, 1) from `generator`: float64 tensors on its device, in [p (1 − s_p), p (1 + s_p)).
    A finite non-zero parameter is drawn even when s_p = 0 (every UAV then flies p, through
    the per-UAV path); 0 and ∞ stay the preset's scalars and draw nothing. The lag order is
    structure, not a parameter, and is kept. Draws go in a fixed order (τ_d, τ, a_max, j_max,
    v_max, K), so a seeded generator gives the same vehicles."""
    if dynamics.is_ideal:
        raise ValueError("the ideal response has no lag, dead time or gain to randomise")

    def draw(value: float, s: float) -> PerUav:
        if value == 0.0 or math.isinf(value):
            return value
        u = torch.rand(shape, generator=generator, dtype=torch.float64, device=generator.device)
        return value * (1.0 + s * (2.0 * u - 1.0))

    return SampledDynamics(
        model=dynamics.model,
        lag_order=dynamics.lag_order,
        dead_time_s=draw(dynamics.dead_time_s, spread.dead_time),
        time_constant_s=draw(dynamics.time_constant_s, spread.time_constant),
        accel_max_mps2=draw(dynamics.accel_max_mps2, spread.limits),
        jerk_max_mps3=draw(dynamics.jerk_max_mps3, spread.limits),
        speed_max_mps=draw(dynamics.speed_max_mps, spread.limits),
        speed_gain=draw(dynamics.speed_gain, spread.speed_gain),
        dead_time_max_s=dynamics.dead_time_s * (1.0 + spread.dead_time),
    )


def _per_uav(x: Any) -> bool:
    return isinstance(x, (np.ndarray, torch.Tensor))


def _vector_factor(value: Any, like: Any) -> Any:
    """A per-UAV float64 parameter [..] as a factor on vectors [.., 2] in `like`'s dtype."""
    if isinstance(like, torch.Tensor):
        return value.to(like.dtype)[..., None]
    return np.asarray(value, dtype=like.dtype)[..., None]


@dataclass(frozen=True)
class VehicleState:
    """The response model's state; leading axes are the batch and the UAVs."""

    velocity_mps: Any  # [..., 2] w, flown
    accel_mps2: Any  # [..., 2] a over the last step
    lagged_mps: Any  # [..., 2] m, first stage of the second-order lag
    commands_mps: Any  # [..., L, 2] the last L commands, newest first


def rest_state(like: Any, shape: tuple[int, ...], dynamics: Dynamics | SampledDynamics, step_s: float) -> VehicleState:
    """A vehicle at rest that has been commanded 0 (hovering); `shape` is the leading axes."""
    length = dynamics.history_steps(step_s)
    if isinstance(like, torch.Tensor):
        def zeros(*s: int) -> Any:
            return torch.zeros(shape + s, dtype=like.dtype, device=like.device)
    else:
        def zeros(*s: int) -> Any:
            return np.zeros(shape + s, dtype=np.float64)
    return VehicleState(zeros(2), zeros(2), zeros(2), zeros(length, 2))


def clip_norm(x: Any, limit: Any) -> Any:
    """x scaled down to |x| <= limit along the last axis (unchanged for an infinite limit);
    `limit` a float or a per-UAV float64 array over x's leading axes."""
    if not _per_uav(limit) and math.isinf(limit):
        return x
    xp = namespace(x)
    norm = xp.sqrt((x * x).sum(-1))[..., None]
    if not _per_uav(limit):
        return x * (limit / norm.clip(1e-12)).clip(None, 1.0)
    limit = _vector_factor(limit, x)
    # torch computes float / tensor as reciprocal(tensor) · float (Tensor.__rtruediv__): the
    # same order here, so that a zero spread flies bit for bit what the scalar limit flies.
    scale = norm.clip(1e-12).reciprocal() * limit if xp is torch else limit / norm.clip(1e-12)
    return x * scale.clip(None, 1.0)


def delayed_command(history: Any, dead_time_s: PerUav, step_s: float) -> Any:
    """r_t / K: the step-mean of the command delayed by τ_d = (n + f) δt, from the history
    [..., L, 2] (newest first); per UAV a gather of entries n and n + 1 when τ_d is an array."""
    if not _per_uav(dead_time_s):
        delay = dead_time_s / step_s
        whole = int(math.floor(delay + 1e-9))
        frac = max(delay - whole, 0.0)
        target = history[..., whole, :]
        if frac > 1e-9:
            target = (1.0 - frac) * target + frac * history[..., whole + 1, :]
        return target
    xp = namespace(dead_time_s)
    delay = dead_time_s / step_s
    whole = xp.floor(delay + 1e-9)
    frac = (delay - whole).clip(0.0, None)
    frac = frac * (frac > 1e-9)  # as the scalar path: a whole number of steps does not blend
    last = history.shape[-2] - 1
    if xp is torch:
        index = whole.to(torch.int64).clamp(0, last - 1).expand(history.shape[:-2])[..., None, None]
        index = index.expand(index.shape[:-1] + (2,))
        now, before = history.gather(-2, index)[..., 0, :], history.gather(-2, index + 1)[..., 0, :]
    else:
        index = np.broadcast_to(np.clip(whole.astype(np.int64), 0, last - 1), history.shape[:-2])[..., None, None]
        now = np.take_along_axis(history, index, -2)[..., 0, :]
        before = np.take_along_axis(history, index + 1, -2)[..., 0, :]
    return _vector_factor(1.0 - frac, history) * now + _vector_factor(frac, history) * before


def lag_factor(time_constant_s: PerUav, step_s: float) -> PerUav:
    """α = 1 − exp(−δt / τ) (1 for τ = 0), a float or per UAV in float64.

    numpy arrays (one vehicle's few UAVs) take libm's exp element by element, the scalar
    path's own, so they match it bit for bit; torch's float64 exp may differ from libm's in
    the last bit, which the cast to the env's float32 removes save for about 2⁻²⁹ of τ."""
    if not _per_uav(time_constant_s):
        return 1.0 - math.exp(-step_s / time_constant_s) if time_constant_s > 0.0 else 1.0
    if isinstance(time_constant_s, np.ndarray):
        return np.vectorize(lambda tau: lag_factor(float(tau), step_s), otypes=[np.float64])(time_constant_s)
    return 1.0 - torch.exp(-step_s / time_constant_s)  # τ = 0: exp(−∞) = 0, α = 1


def respond(state: VehicleState, command_mps: Any, dynamics: Dynamics | SampledDynamics, step_s: float) -> VehicleState:
    """One step δt: the flown velocity after commanding `command_mps` ([..., 2]) this step;
    `dynamics` a `Dynamics` (every UAV alike) or a `SampledDynamics` (per UAV)."""
    xp = namespace(command_mps)
    cat = torch.cat if xp is torch else np.concatenate
    history = cat([command_mps[..., None, :], state.commands_mps[..., :-1, :]], -2)
    target = delayed_command(history, dynamics.dead_time_s, step_s)
    gain = dynamics.speed_gain
    if _per_uav(gain):
        target = _vector_factor(gain, target) * target
    elif gain != 1.0:
        target = gain * target
    alpha = lag_factor(dynamics.time_constant_s, step_s)
    if _per_uav(alpha):
        alpha = _vector_factor(alpha, target)
    lagged = state.lagged_mps
    if dynamics.lag_order == 2:
        lagged = lagged + alpha * (target - lagged)
        target = lagged
    wanted = alpha * (target - state.velocity_mps) / step_s
    accel = state.accel_mps2 + clip_norm(wanted - state.accel_mps2, dynamics.jerk_max_mps3 * step_s)
    accel = clip_norm(accel, dynamics.accel_max_mps2)
    velocity = clip_norm(state.velocity_mps + accel * step_s, dynamics.speed_max_mps)
    accel = (velocity - state.velocity_mps) / step_s
    return VehicleState(velocity, accel, lagged, history)


def stop(state: VehicleState, stopped: Any) -> VehicleState:
    """Velocity, acceleration and lag stage set to 0 where `stopped` ([...] bool): the safety
    controller halted the vehicle at the field's edge. Commands already sent stay in flight."""
    keep = ~stopped[..., None]
    return VehicleState(state.velocity_mps * keep, state.accel_mps2 * keep, state.lagged_mps * keep, state.commands_mps)


__all__ = [
    "IDEAL", "MODELS", "PARAMETERS", "PRESETS", "Dynamics", "SampledDynamics", "Spread",
    "VehicleState", "clip_norm", "custom", "delayed_command", "lag_factor", "preset", "respond", "rest_state",
    "sample_dynamics", "stop",
]
