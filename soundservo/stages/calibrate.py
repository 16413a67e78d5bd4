"""Calibrate the microphone pair from a slow turn in place before a steady source (docs/design.md, "The rig").

The robot turns about its drive axle through `turn` radians while a loudspeaker plays; each window of
`/audio` gives one TDOA, paired with the odometry heading theta at its middle. A far source at bearing
beta0 (from the axle, at the start of the turn) then gives the far-field model of the conventions,

    tau(theta) = A sin(beta0 - theta) + (A D_x / 2 l) sin 2 (beta0 - theta) + tau_0,

A = d / c, the second harmonic being the near-field term of the midpoint M circling the axle at D_x
(l: the source's distance from the axle), tau_0 a constant inter-channel delay of the sound card. It
is linear in its coefficients: a robust least-squares fit (outliers, i.e. reflections, dropped by
their residual) gives A, beta0 and the residual. With the source's distance given, the exact 3D
geometry (`exact_tau`) is fitted instead, which also gives D_x and accounts for a source above or
below the microphones: a turn in place only ever measures A cos(elevation).

The channel order: a swapped pair gives -tau, which is the same curve for the source at beta0 + pi;
the source is placed where the user says (`stated_bearing`, ahead by default), so a fit that puts it
behind means swapped channels.

Pure: `CalibrateStage` takes `/audio` messages and odometry, returns `/tdoa/peaks` (one peak per
window, for the log) and the turn's `/cmd_vel`; `fit_turn` does the maths.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from soundservo.errors import RunFailure
from soundservo.log.records import Audio, CmdVel, Message, Odometry, TdoaPeaks
from soundservo.log.topics import AUDIO, CMD_VEL, ODOM, PEAKS, TF
from soundservo.stages._pair import BAND, UPSAMPLE, agreement, frames_of, pair_correlation, refine_peak

__all__ = [
    "CalibrateStage",
    "CalibrationRefused",
    "TurnFit",
    "TurnPlan",
    "exact_tau",
    "fit_turn",
    "follow_curve",
]

_NS = 1_000_000_000
WINDOW = 0.085  # s of audio per TDOA (4096 samples at 48 kHz): the turn moves the source < 2 deg in it
MAX_SPACING = 1.0  # m: the widest pair looked for (lags searched within +-MAX_SPACING / c)
HEARD_MIN = 0.25  # share of the still windows whose TDOAs agree (one source) before the robot turns
STILL_Z_MIN = 5.0  # or: the still windows' mean GCC peaks this many robust sigmas above its median lag
INLIERS_MIN = 0.6  # share of the heard windows the model must explain
RESIDUAL_MAX = 20e-6  # s: RMS residual of the explained windows (about one sample at 48 kHz)
D_SIGMA_MAX = 0.004  # relative standard error of d above which the fit is refused
D_X_SIGMA_MAX = 0.01  # m: standard error of D_x above which D_x is not claimed (the residuals' correlation
# along the turn counted: a reflection's bias is smooth, not independent from window to window)
D_X_RESIDUAL_MAX = 10e-6  # s: RMS residual above which D_x is not claimed: a misfit of half a sample bends the curve
# as much as the near field's term does (d is still right: it rests on the whole curve, D_x on its bend)
D_X_RANGE = (-0.5, 0.5)  # m: where the pair's midpoint can be on a robot (ahead of the axle > 0); outside, not claimed
HALVES_MAX = 0.02  # relative difference of d fitted on each half of the turn above which the fit is refused: a
# reflection that captured the curve over part of the turn bends it there
NOMINAL_DISTANCE = 1.5  # m: the source's distance assumed when not given (the pair's own near field, (d/2l)^2,
# then biases d by < 0.3 % for l in 1-3 m at d = 0.4 m, against about 1 % for the far-field sinusoid)
TURN_MIN = math.radians(180)  # rad: a shorter turn cannot tell A from beta0
HARMONIC2_MIN = math.radians(270)  # rad: the second harmonic is fitted only over this much turn
WIDTH_RATIO = 1.094  # the direct peak's median width, over a flat band's (`flat_band_width`), above which the
# source's band is too narrow (speech) to keep the floor's reflection (same bearing, a TDOA cos(elevation)
# smaller) from pulling d low: white noise's peaks are 1.0 of it, speech's 1.1-2 (15 us at 48 kHz)
_OUTLIER_K = 3.0  # residuals beyond this many robust standard deviations are reflections
_OUTLIER_FLOOR = 5e-6  # s: never call a residual below this an outlier (a quarter sample)


class CalibrationRefused(RunFailure):
    """The turn's data do not support a calibration (no source, too little turn, a poor fit)."""


# -------------------------------------------------------------------------------------------- the fit


def exact_tau(
    theta: np.ndarray, *, d: float, beta0: float, d_x: float, distance: float, dz: float, c: float, offset: float = 0.0
) -> np.ndarray:
    """Exact TDOA (s) at headings `theta` (rad) of a robot turning about its axle, the source at
    `distance` (m, horizontal, from the axle) and bearing `beta0` (rad, at theta = 0), `dz` (m) above
    the microphones; left microphone at (D_x, +d/2) in the robot frame."""
    th = np.asarray(theta, dtype=np.float64)
    mx, my = d_x * np.cos(th), d_x * np.sin(th)
    ox, oy = -0.5 * d * np.sin(th), 0.5 * d * np.cos(th)  # M -> left microphone
    sx, sy = distance * math.cos(beta0), distance * math.sin(beta0)
    r_left = np.sqrt((sx - mx - ox) ** 2 + (sy - my - oy) ** 2 + dz**2)
    r_right = np.sqrt((sx - mx + ox) ** 2 + (sy - my + oy) ** 2 + dz**2)
    return (r_right - r_left) / c + offset


@dataclass(frozen=True)
class TurnFit:
    """What a turn says about the rig (SI units; angles in rad).

    Attributes:
        d: microphone spacing (m), d_sigma its standard error. a: A = d / c (s) as measured, times
            cos(elevation) when the source's height is not known.
        swapped: the channels are in the wrong order (channel 0 is the right microphone).
        bearing: the source's bearing from the axle at the start of the turn (rad, true channel order).
        d_x: D_x (m) when estimated, else None; d_x_sigma its standard error.
        near_field: the second harmonic's ratio D_x / l (the source's distance unknown), else None.
        offset: constant inter-channel delay tau_0 (s). residual: RMS residual of the inliers (s).
        windows: windows fitted; inliers: those the model explains. turn: the range turned (rad).
        exact: the exact geometry was fitted (the source's distance was given).
        d_x_why: why D_x was not estimated ("" when it was, or when the distance was not given).
        halves: d (m) fitted on the first and on the second half of the turn, D_x held.
    """

    d: float
    d_sigma: float
    a: float
    swapped: bool
    bearing: float
    d_x: float | None
    d_x_sigma: float | None
    near_field: float | None
    offset: float
    residual: float
    windows: int
    inliers: int
    turn: float
    exact: bool
    d_x_why: str = ""
    halves: tuple[float, float] | None = None


def _design(theta: np.ndarray, harmonics: int) -> np.ndarray:
    cols = [np.ones_like(theta)]
    for k in range(1, harmonics + 1):
        cols += [np.cos(k * theta), np.sin(k * theta)]
    return np.stack(cols, axis=1)


def _robust_lstsq(X: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least squares with iterated rejection of residuals beyond _OUTLIER_K robust sigmas: (coef, inliers)."""
    keep = np.ones(len(y), dtype=bool)
    coef = np.zeros(X.shape[1])
    for _ in range(8):
        coef = np.linalg.lstsq(X[keep], y[keep], rcond=None)[0]
        res = y - X @ coef
        sigma = 1.4826 * np.median(np.abs(res[keep] - np.median(res[keep])))
        new = np.abs(res) <= max(_OUTLIER_K * sigma, _OUTLIER_FLOOR)
        if np.array_equal(new, keep) or new.sum() < X.shape[1] + 2:
            break
        keep = new
    return coef, keep


def _sigma_of(X: np.ndarray, res: np.ndarray) -> np.ndarray:
    """Covariance of least-squares coefficients for design X and residuals `res`."""
    dof = max(1, len(res) - X.shape[1])
    return np.linalg.pinv(X.T @ X) * float(res @ res) / dof


def _harmonic_fit(theta: np.ndarray, tau: np.ndarray, harmonics: int) -> tuple[dict[str, float], np.ndarray, float]:
    """The linear model's A, beta0, B (second harmonic's amplitude), tau_0 and sigma(A); inliers; rms."""
    X = _design(theta, harmonics)
    coef, keep = _robust_lstsq(X, tau)
    res = tau[keep] - X[keep] @ coef
    cov = _sigma_of(X[keep], res)
    o, c1, s1 = coef[0], coef[1], coef[2]  # A sin(b0 - th) = A sin b0 cos th - A cos b0 sin th
    a, beta0 = math.hypot(c1, s1), math.atan2(c1, -s1)
    g = np.array([0.0, c1 / a, s1 / a] + [0.0] * (len(coef) - 3))  # dA/dcoef
    b = 0.0
    if harmonics >= 2:  # B sin 2(b0 - th): coefficients B sin 2b0 (cos 2th), -B cos 2b0 (sin 2th)
        b = coef[3] * math.sin(2 * beta0) - coef[4] * math.cos(2 * beta0)
    out = {"a": a, "beta0": beta0, "b": b, "offset": o, "a_sigma": math.sqrt(max(0.0, float(g @ cov @ g)))}
    return out, keep, float(np.sqrt(np.mean(res**2)))


def _exact_fit(
    theta: np.ndarray, tau: np.ndarray, start: dict[str, float], *, distance: float, dz: float, c: float,
    d_x: float, with_d_x: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """The exact geometry fitted to the inliers: params (d, beta0, tau_0[, D_x]), their sigmas, residuals (s)."""
    from scipy.optimize import least_squares

    def model(p: np.ndarray) -> np.ndarray:
        dx = p[3] if with_d_x else d_x
        return exact_tau(theta, d=p[0], beta0=p[1], d_x=dx, distance=distance, dz=dz, c=c, offset=p[2])

    p0 = [start["a"] * c, start["beta0"], start["offset"], *([d_x] if with_d_x else [])]
    sol = least_squares(lambda p: model(p) - tau, p0, x_scale=[0.01, 0.01, 1e-6, 0.01][: len(p0)])
    res = sol.fun
    cov = np.linalg.pinv(sol.jac.T @ sol.jac) * float(res @ res) / max(1, len(res) - len(p0))
    return sol.x, np.sqrt(np.maximum(np.diag(cov), 0.0)), np.asarray(res)


def correlation_factor(res: np.ndarray) -> float:
    """sqrt((1 + rho) / (1 - rho)), rho the lag-1 autocorrelation of the residuals in turn order (>= 0,
    at most 0.95): how much a least-squares sigma that assumes independent residuals is too small (AR(1))."""
    r = np.asarray(res, dtype=np.float64) - float(np.mean(res)) if len(res) > 2 else np.zeros(0)
    den = float(r @ r)
    rho = min(0.95, max(0.0, float(r[1:] @ r[:-1]) / den)) if den > 0 else 0.0
    return math.sqrt((1 + rho) / (1 - rho))


def _d_x_claim(value: float, sigma: float, rms: float) -> str:
    """Why D_x = `value` +- `sigma` (m), from a fit of RMS residual `rms` (s), is not claimed, "" when it is."""
    if rms > D_X_RESIDUAL_MAX:
        return f"the turn's TDOAs miss the model by {rms * 1e6:.0f} us RMS, too much to read the near field's bend"
    if sigma > D_X_SIGMA_MAX:
        return f"its fit is too uncertain: +- {sigma * 100:.1f} cm"
    if not D_X_RANGE[0] <= value <= D_X_RANGE[1]:
        return f"its fit, {value:.2f} m, is off the robot"
    return ""


def _halves(theta: np.ndarray, tau: np.ndarray, start: dict[str, float], *, distance: float, dz: float, c: float,
            d_x: float) -> tuple[float, float]:  # fmt: skip
    """d (m) fitted on each half of the turn's range, D_x held at `d_x`."""
    mid = 0.5 * (float(theta.min()) + float(theta.max()))
    out = []
    for part in (theta < mid, theta >= mid):
        p, _, _ = _exact_fit(theta[part], tau[part], start, distance=distance, dz=dz, c=c, d_x=d_x, with_d_x=False)
        out.append(float(p[0]))
    return out[0], out[1]


_GRID_A = 8  # coarse grid step of A, in correlation lags (1 / UPSAMPLE sample each)
_GRID_BETA = math.radians(2)  # coarse grid step of beta0
_HOUGH_TOLERANCE = 12  # lags (1.5 samples): a curve collects each window's peak this near it (the harmonics,
# the offset and the odometry's lag the first-harmonic curve leaves out)
_PICK_WIDE, _PICK_NARROW = 4.0, 1.5  # samples: where a window's peak is looked for around the curve


def _surface(theta: np.ndarray, corr: np.ndarray, a_values: np.ndarray, betas: np.ndarray) -> np.ndarray:
    """S[b, a] = sum over windows k of corr[k] at the lag of a sin(beta_b - theta_k) (lags of the rows)."""
    reach = corr.shape[1] // 2
    rows = np.arange(len(theta))[None, :]
    out = np.empty((len(betas), len(a_values)))
    for i, b in enumerate(betas):
        lag = np.rint(a_values[:, None] * np.sin(b - theta)[None, :]).astype(np.int64) + reach
        out[i] = corr[rows, np.clip(lag, 0, 2 * reach)].sum(axis=1)
    return out


def _pick(corr: np.ndarray, centre: np.ndarray, half: int) -> np.ndarray:
    """Each row's highest local maximum within +-half lags of `centre` (lags from the row's middle),
    refined; NaN where the range holds no local maximum."""
    reach = corr.shape[1] // 2
    out = np.full(len(corr), np.nan)
    for k, row in enumerate(corr):
        c = round(centre[k]) + reach
        lo, hi = max(1, c - half), min(len(row) - 1, c + half + 1)
        if hi - lo < 3:
            continue
        i = lo + int(np.argmax(row[lo:hi]))
        if row[i - 1] < row[i] >= row[i + 1]:
            out[k] = refine_peak(row, i) - reach
    return out


_HARMONIC2_SHARE = 0.3  # the second harmonic searched up to this share of A: D_x / 2 l up to 0.3


def _curve_sum(corr: np.ndarray, lags: np.ndarray) -> float:
    """Sum over the rows of `corr` at `lags` (from each row's middle, rounded)."""
    reach = corr.shape[1] // 2
    idx = np.clip(np.rint(lags).astype(np.int64) + reach, 0, 2 * reach)
    return float(corr[np.arange(len(corr)), idx].sum())


def _with_harmonic2(theta: np.ndarray, corr: np.ndarray, a: float, beta: float) -> np.ndarray:
    """The curve a sin(beta - theta) + b sin 2(beta - theta) (lags) whose b collects the most of `corr`,
    then a and beta re-searched with that b: the near field's second harmonic (D_x / 2 l of A, same
    beta0) bends the curve by more than the first grid's tolerance when D_x is large and the source near."""
    def curve(a_: float, beta_: float, b_: float) -> np.ndarray:
        return a_ * np.sin(beta_ - theta) + b_ * np.sin(2 * (beta_ - theta))

    b = 0.0
    for _ in range(3):  # coordinate ascent: b, then a and beta near the first grid's (b moves them)
        b_values = np.arange(-_HARMONIC2_SHARE * a, _HARMONIC2_SHARE * a + 1, 2.0)
        b = float(b_values[int(np.argmax([_curve_sum(corr, curve(a, beta, v)) for v in b_values]))])
        grid = [(a + da, beta + db) for da in np.arange(-6 * _GRID_A, 6 * _GRID_A + 1, 2.0)
                for db in np.linspace(-2.5 * _GRID_BETA, 2.5 * _GRID_BETA, 21)]  # fmt: skip
        a, beta = grid[int(np.argmax([_curve_sum(corr, curve(a_, beta_, b)) for a_, beta_ in grid]))]
    return curve(a, beta, b)


def follow_curve(theta: np.ndarray, corr: np.ndarray, lag_step: float) -> np.ndarray:
    """The TDOA (s) of each window on the one curve tau = A sin(beta0 - theta) (+ harmonics) that
    collects the most correlation over all windows, NaN where a window has no peak near it.

    Summing every window's GCC along a candidate curve (a Hough transform of the turn) finds the direct
    sound even where reverberation makes most windows' best peak a reflection.

    Args:
        theta: heading of each window (rad). corr: (windows, 2 reach + 1) GCC at lags -reach..reach.
        lag_step: seconds per lag.
    """
    from scipy.ndimage import maximum_filter1d

    reach = corr.shape[1] // 2
    corr_in, corr = corr, maximum_filter1d(corr, 2 * _HOUGH_TOLERANCE + 1, axis=1)
    a_values = np.arange(_GRID_A, reach + 1, _GRID_A, dtype=np.float64)
    betas = np.arange(-math.pi, math.pi, _GRID_BETA)
    s = _surface(theta, corr, a_values, betas)
    ib, ia = np.unravel_index(int(np.argmax(s)), s.shape)
    fine_a = np.arange(a_values[ia] - _GRID_A, a_values[ia] + _GRID_A + 1, 1.0)
    fine_b = betas[ib] + np.linspace(-_GRID_BETA, _GRID_BETA, 21)
    s = _surface(theta, corr, fine_a, fine_b)
    ib, ia = np.unravel_index(int(np.argmax(s)), s.shape)
    centre = fine_a[ia] * np.sin(fine_b[ib] - theta)
    if np.ptp(theta) >= HARMONIC2_MIN:
        centre = _with_harmonic2(theta, corr, fine_a[ia], fine_b[ib])
    corr = corr_in
    picks = _pick(corr, centre, int(_PICK_WIDE * UPSAMPLE))
    ok = np.isfinite(picks)
    if ok.sum() > 10:  # the harmonics and the offset the first curve left out, then closer picks
        harmonics = 2 if np.ptp(theta) >= HARMONIC2_MIN else 1
        X = _design(theta, harmonics)
        coef, _ = _robust_lstsq(X[ok], picks[ok])
        picks = _pick(corr, X @ coef, int(_PICK_NARROW * UPSAMPLE))
    return picks * lag_step


def _peak_z(row: np.ndarray) -> float:
    """How far a correlation's highest lag stands above its median lag, in robust sigmas (MAD)."""
    med = float(np.median(row))
    mad = 1.4826 * float(np.median(np.abs(row - med)))
    return (float(row.max()) - med) / mad if mad > 0 else 0.0


_CURVATURE_SPAN = 0.76  # of a flat band's peak width: the finite difference's step for the peak's curvature


def flat_band_width(rate: int) -> float:
    """The correlation peak's width (s), 1 / (2 pi f_rms), of a source flat over the pair's band
    (`_pair.BAND`, up to the Nyquist frequency of `rate` Hz): 13.8 us at 44.1 or 48 kHz, 34 us at 16 kHz."""
    lo, hi = BAND[0], min(BAND[1], 0.5 * rate)
    f_rms = math.sqrt((hi**3 - lo**3) / (3.0 * (hi - lo)))
    return 1.0 / (2 * math.pi * f_rms)


def width_max(rate: int) -> float:
    """The widest direct peak (s) a calibration at `rate` Hz accepts (WIDTH_RATIO of a flat band's)."""
    return WIDTH_RATIO * flat_band_width(rate)


def peak_width(corr: np.ndarray, tau: np.ndarray, lag_step: float) -> float:
    """Median width (s) of the windows' peaks at `tau` (s; NaN: none): sqrt(-g / g'') of each
    correlation row g, g'' over +-_CURVATURE_SPAN of a flat band's width (half a sample at 48 kHz: the
    same share of the peak at any rate); 1 / (2 pi B) for a band of RMS width B. NaN when no peak."""
    reach = corr.shape[1] // 2
    rate = round(1.0 / (lag_step * UPSAMPLE))
    h = max(1, round(_CURVATURE_SPAN * flat_band_width(rate) / lag_step))
    widths = []
    for row, t in zip(corr, tau, strict=True):
        if not np.isfinite(t):
            continue
        i = min(max(h, round(t / lag_step) + reach), len(row) - 1 - h)
        curv = (row[i - h] - 2 * row[i] + row[i + h]) / (h * lag_step) ** 2
        if curv < 0 < row[i]:
            widths.append(math.sqrt(-row[i] / curv))
    return float(np.median(widths)) if widths else math.nan


def _wrap(x: float) -> float:
    return math.atan2(math.sin(x), math.cos(x))


def fit_turn(
    theta: np.ndarray,
    tau: np.ndarray,
    *,
    c: float,
    d_x: float,
    distance: float | None = None,
    dz: float = 0.0,
    stated_bearing: float = 0.0,
) -> TurnFit:
    """Fit the turn's TDOAs `tau` (s) against the headings `theta` (rad, unwrapped, any origin).

    Args:
        c: speed of sound (m/s). d_x: the assumed D_x (m), kept when it cannot be estimated.
        distance: the source's horizontal distance from the axle (m), None when unknown.
        dz: the source's height above the microphones (m); used only with `distance`.
        stated_bearing: where the user put the source (rad, at the start of the turn): within 90 deg of
            it the channel order is right, opposite it the channels are swapped.

    Raises:
        CalibrationRefused: too few windows, too little turn, a poor or uncertain fit.
    """
    theta = np.asarray(theta, dtype=np.float64) - float(theta[0]) if len(theta) else np.zeros(0)
    tau = np.asarray(tau, dtype=np.float64)
    turn = float(np.ptp(theta)) if len(theta) else 0.0
    heard = len(tau)
    on_curve = np.isfinite(tau)  # NaN: a window with no peak near the source's curve
    theta, tau = theta[on_curve], tau[on_curve]
    if turn < TURN_MIN:
        raise CalibrationRefused(
            f"the robot turned only {math.degrees(turn):.0f} deg while the source was heard; "
            f"a calibration needs at least {math.degrees(TURN_MIN):.0f} deg (360 is best)"
        )
    if len(tau) < 20:
        raise CalibrationRefused(f"only {len(tau)} windows heard the source; play it louder or longer")
    harmonics = 2 if turn >= HARMONIC2_MIN else 1
    lin, keep, rms = _harmonic_fit(theta, tau, harmonics)
    swapped = abs(_wrap(lin["beta0"] - stated_bearing)) > math.pi / 2
    inliers = int(keep.sum())
    _refuse_poor(inliers, heard, rms)
    sign = -1.0 if swapped else 1.0
    beta0 = _wrap(lin["beta0"] + (math.pi if swapped else 0.0))
    d_x_fit = d_x_sigma = near = None
    offset = sign * lin["offset"]
    exact = distance is not None
    start = {**lin, "beta0": beta0, "offset": offset}
    with_d_x = harmonics == 2
    geometry = {"distance": distance or NOMINAL_DISTANCE, "dz": dz, "c": c}
    p, s, res = _exact_fit(theta[keep], sign * tau[keep], start, **geometry, d_x=d_x, with_d_x=with_d_x)
    rms = float(np.sqrt(np.mean(res**2)))
    d, d_sigma, beta0, offset = float(p[0]), float(s[0]), _wrap(float(p[1])), float(p[2])
    why = ""
    if with_d_x and exact:
        why = _d_x_claim(float(p[3]), float(s[3]) * correlation_factor(res), rms)
        if not why:
            d_x_fit, d_x_sigma = float(p[3]), float(s[3]) * correlation_factor(res)
    if exact and not with_d_x:
        why = f"the turn was less than {math.degrees(HARMONIC2_MIN):.0f} deg"
    if with_d_x and not exact:
        near = float(p[3]) / NOMINAL_DISTANCE  # only D_x / l is known without the distance
    a = d / c
    if not (0.0 < d <= MAX_SPACING) or d_sigma > D_SIGMA_MAX * d:
        raise CalibrationRefused(
            f"the fit is too uncertain (d = {d * 100:.1f} +- {d_sigma * 100:.2f} cm); "
            "turn slower, through 360 deg, with the source louder and nearer (1-2 m)"
        )
    fitted = {"a": a, "beta0": beta0, "offset": offset}
    halves = _halves(theta[keep], sign * tau[keep], fitted, **geometry, d_x=float(p[3]) if with_d_x else d_x)
    if abs(halves[0] - halves[1]) > HALVES_MAX * d:
        raise CalibrationRefused(
            f"the two halves of the turn disagree on d ({halves[0] * 100:.1f} and {halves[1] * 100:.1f} cm): a "
            "reflection took over part of the turn; move the source away from walls, nearer the robot (1-2 m)"
        )
    return TurnFit(d, d_sigma, a, swapped, beta0, d_x_fit, d_x_sigma, near, offset, rms, heard, inliers, turn,
                   exact, why, halves)  # fmt: skip


def _refuse_poor(inliers: int, windows: int, rms: float) -> None:
    if inliers < INLIERS_MIN * windows:
        raise CalibrationRefused(
            f"only {inliers} of {windows} windows fit one source turning (too much reverberation or noise, "
            "or the source moved); bring the source nearer (1-2 m), away from walls"
        )
    if rms > RESIDUAL_MAX:
        raise CalibrationRefused(
            f"the TDOAs scatter by {rms * 1e6:.0f} us around the fit (more than {RESIDUAL_MAX * 1e6:.0f}); "
            "too much reverberation or noise: bring the source nearer (1-2 m)"
        )


# ------------------------------------------------------------------------------------------- the stage


@dataclass(frozen=True)
class TurnPlan:
    """The calibration turn: still for `settle` s (is a source there?), then in place at `rate` rad/s
    until the odometry has turned `turn` rad, then still for `settle_after` s. `timeout_factor`: the
    turn is refused when it takes longer than this many times turn / rate (plus the ramps)."""

    turn: float = 2 * math.pi
    rate: float = math.radians(20)
    settle: float = 2.0
    settle_after: float = 0.5
    timeout_factor: float = 2.0

    def __post_init__(self) -> None:
        if not (0 < self.turn <= 4 * math.pi and self.rate > 0 and self.settle > 0 and self.settle_after >= 0):
            raise ValueError(f"bad turn plan {self}")


@dataclass
class CalibrateStage:
    """Listen still, turn in place, then fit (see the module docstring).

    `process(/audio)` returns the windows' `/tdoa/peaks` and the `/cmd_vel` to send now; the caller
    sends it and gives back the robot's odometry with `odometry(odom, log_time)`. `done` is true once
    the turn and the last still period are over; then `fit()` gives the result.

    `d`, `d_x`: the model the run starts from (the `/tdoa/peaks` carry A = d / c; D_x is kept when the
    turn cannot estimate it).

    Raises (from `process`): CalibrationRefused when the still windows hear no source (before any
    motion), or when the odometry does not turn.
    """

    plan: TurnPlan = field(default_factory=TurnPlan)
    c: float = 343.0
    d: float = 0.31
    d_x: float = 0.1
    distance: float | None = None
    dz: float = 0.0
    stated_bearing: float = 0.0
    name: str = "calibrate"
    topics: frozenset[str] = frozenset({AUDIO})
    writes: frozenset[str] = frozenset({PEAKS, CMD_VEL, ODOM, TF})

    def __post_init__(self) -> None:
        self._buf: np.ndarray | None = None
        self._buf_start = 0  # ns of the buffer's first sample
        self._rate = 0
        self._t0: int | None = None
        self._windows: list[tuple[int, float, float]] = []  # (middle ns, best peak's tau s, its score)
        self._corr: list[np.ndarray] = []  # each window's GCC at the lags of MAX_SPACING
        self._headings: list[tuple[int, float]] = []  # (log_time ns, theta rad)
        self.phase = "settle"  # settle -> turn -> after -> done
        self._phase_t = 0
        self._theta0: float | None = None
        self.width = math.nan  # s: the direct peak's median width over the turn (`peak_width`), once fitted

    @property
    def done(self) -> bool:
        return self.phase == "done"

    # -- input ---------------------------------------------------------------------------------

    def odometry(self, odom: Odometry, log_time: int) -> None:
        """The robot's heading as it was when the audio up to `log_time` (ns) had arrived (unwrapped here:
        a robot's odometry may wrap it into (-pi, pi])."""
        theta = odom.theta
        if self._headings:
            last = self._headings[-1][1]
            theta = last + _wrap(theta - last)
        self._headings.append((log_time, theta))

    def process(self, msg: Message) -> list[Message]:
        audio = msg.record
        if not isinstance(audio, Audio):
            return []
        self._check_audio(audio)
        out = self._windows_of(audio)
        return [*out, *self._command(audio.end)]

    def finish(self) -> list[Message]:
        return []

    def _check_audio(self, audio: Audio) -> None:
        from soundservo.errors import BadInput

        if audio.channels != 2:
            raise BadInput(f"/audio has {audio.channels} channel(s); a calibration needs two (left, right)")
        if self._rate and audio.rate != self._rate:
            raise BadInput(f"/audio changes its rate from {self._rate} to {audio.rate} Hz")
        self._rate = audio.rate

    def _windows_of(self, audio: Audio) -> list[Message]:
        if self._buf is None:
            self._buf, self._buf_start, self._t0 = audio.samples[:0], audio.stamp, audio.stamp
        self._buf = np.concatenate([self._buf, audio.samples])
        n = round(WINDOW * audio.rate)
        out = []
        while len(self._buf) >= n:
            x, self._buf = self._buf[:n], self._buf[n:]
            mid = self._buf_start + (n * _NS) // (2 * audio.rate)
            end = self._buf_start + (n * _NS) // audio.rate
            self._buf_start = end
            corr = pair_correlation(frames_of(x / 32768.0), audio.rate, MAX_SPACING / self.c)
            i = int(np.argmax(corr))
            tau = (refine_peak(corr, i) - len(corr) // 2) / (audio.rate * UPSAMPLE)
            self._windows.append((mid, tau, float(corr[i])))
            self._corr.append(corr.astype(np.float32))
            peaks = TdoaPeaks(end, [tau], [float(corr[i])], self.d / self.c)
            out.append(Message(PEAKS, end, peaks))
        return out

    # -- the turn ------------------------------------------------------------------------------

    def _heading(self) -> float | None:
        return self._headings[-1][1] if self._headings else None

    def _command(self, now: int) -> list[Message]:
        assert self._t0 is not None
        elapsed = (now - self._t0) / _NS
        p = self.plan
        if self.phase == "settle" and elapsed >= p.settle:
            self._check_heard()
            self.phase, self._phase_t, self._theta0 = "turn", now, self._heading()
        if self.phase == "turn":
            return self._turning(now)
        if self.phase == "after" and (now - self._phase_t) / _NS >= p.settle_after:
            self.phase = "done"
        return [Message(CMD_VEL, now, CmdVel(0.0, 0.0))] if self.phase != "settle" else []

    def _turning(self, now: int) -> list[Message]:
        p = self.plan
        theta = self._heading()
        if self._theta0 is None:
            self._theta0 = theta
        turned = 0.0 if theta is None or self._theta0 is None else theta - self._theta0
        if turned >= p.turn:
            self.phase, self._phase_t = "after", now
            return [Message(CMD_VEL, now, CmdVel(0.0, 0.0))]
        took = (now - self._phase_t) / _NS
        if took > p.timeout_factor * p.turn / p.rate + 3.0:
            raise CalibrationRefused(
                f"the robot did not turn: its odometry says {math.degrees(turned):.0f} deg after {took:.0f} s "
                f"of commanding {math.degrees(p.rate):.0f} deg/s (motors off, e-stop, or blocked?)"
            )
        return [Message(CMD_VEL, now, CmdVel(0.0, p.rate))]

    def _check_heard(self) -> None:
        """Refuse to turn when the still windows hear no source: their best peaks do not agree and
        their pooled correlation has no peak above the lags' spread (speech's pauses and reflections
        scatter single windows; independent noise has neither)."""
        _, heard = agreement(np.array([tau for _, tau, _ in self._windows]))
        z = _peak_z(np.mean(self._corr, axis=0)) if self._corr else 0.0
        if heard < HEARD_MIN and z < STILL_Z_MIN:
            raise CalibrationRefused(
                f"no steady source: only {heard:.0%} of the first {self.plan.settle:g} s of windows agree on one "
                "(play speech or noise from a loudspeaker 1-3 m in front of the robot); the robot did not move"
            )

    # -- the result ----------------------------------------------------------------------------

    def samples(self) -> tuple[np.ndarray, np.ndarray]:
        """(theta rad, tau s) of the windows on the source's curve (`follow_curve`), each window's
        heading interpolated from the odometry on the audio clock."""
        if not self._headings or not self._windows:
            return np.zeros(0), np.zeros(0)
        t_h = np.array([t for t, _ in self._headings], dtype=np.float64)
        th = np.array([h for _, h in self._headings])
        mid = np.array([t for t, _, _ in self._windows], dtype=np.float64)
        use = (mid >= t_h[0]) & (mid <= t_h[-1])
        if use.sum() < 20:
            return np.zeros(0), np.zeros(int(use.sum()))
        theta = np.interp(mid[use], t_h, th)
        corr = np.stack([c for c, u in zip(self._corr, use, strict=True) if u]).astype(np.float64)
        lag_step = 1.0 / (self._rate * UPSAMPLE)
        tau = follow_curve(theta - theta[0], corr, lag_step)
        self.width = peak_width(corr, tau, lag_step)
        return theta, tau

    def fit(self) -> TurnFit:
        """Fit the turn (see `fit_turn`); CalibrationRefused when the data do not support it."""
        theta, tau = self.samples()
        widest = width_max(self._rate) if self._rate else math.inf
        if self.width > widest:
            raise CalibrationRefused(
                f"the source's sound is too narrow-band (its peaks are {self.width * 1e6:.0f} us wide, more than "
                f"{widest * 1e6:.0f}): the floor's reflection would bias d; play white noise instead of speech"
            )
        return fit_turn(theta, tau, c=self.c, d_x=self.d_x, distance=self.distance, dz=self.dz,
                        stated_bearing=self.stated_bearing)  # fmt: skip

    def parameters(self) -> dict[str, Any]:
        p = self.plan
        return {
            "turn_deg": math.degrees(p.turn), "rate_deg_s": math.degrees(p.rate), "settle": p.settle,
            "c": self.c, "d_x": self.d_x, "distance": self.distance, "dz": self.dz,
            "stated_bearing_deg": math.degrees(self.stated_bearing), "window": WINDOW,
        }  # fmt: skip
