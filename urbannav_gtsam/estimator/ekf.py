"""GPS-only extended Kalman filter baseline (the paper's "Kalman filter GPS" comparison).

State: ECEF position [m] (3), ECEF velocity [m/s] (3), one receiver clock bias per system as
c*bias [m], clock drift [m/s]. Constant-velocity process with white acceleration noise;
pseudorange updates with the same measurement model as the factor graph (Sagnac inside),
Doppler updates as range rates. Same ``PseudorangeSet`` input as the factor graph.
"""

from __future__ import annotations

import logging

import numpy as np

from ..geodesy import sigma_enu
from ..records import SPEED_OF_LIGHT, Estimate, PseudorangeSet
from .config import EkfConfig
from .fgo import OMEGA_E

log = logging.getLogger("urbannav_gtsam.estimator")


class GnssEkf:
    """Extended Kalman filter on pseudoranges (+ Doppler when present)."""

    def __init__(self, cfg: EkfConfig | None = None) -> None:
        self.cfg = cfg or EkfConfig()
        self.x: np.ndarray | None = None
        self.P: np.ndarray | None = None
        self.systems: list[str] = []
        self._t_prev = None

    def _bias_index(self, system: str) -> int:
        return 6 + self.systems.index(system)

    @property
    def _drift_index(self) -> int:
        return 6 + len(self.systems)

    def _add_system(self, system: str, bias_m: float) -> None:
        n = self.x.shape[0]
        d = self.x[-1]
        P = self.P
        x = np.concatenate([self.x[:-1], [bias_m, d]])
        Pn = np.zeros((n + 1, n + 1))
        Pn[: n - 1, : n - 1] = P[: n - 1, : n - 1]
        Pn[n, n] = P[n - 1, n - 1]
        Pn[: n - 1, n] = Pn[n, : n - 1] = P[: n - 1, n - 1]
        Pn[n - 1, n - 1] = 1e8
        self.systems.append(system)
        self.x, self.P = x, Pn

    def predicted_position(self, t) -> np.ndarray:
        """ECEF [m] of the state moved on to ``t`` by its velocity (before the epoch's update)."""
        dt = t - self._t_prev
        return self.x[:3] + self.x[3:6] * dt

    def step(
        self,
        prs: PseudorangeSet,
        init_pos_ecef_m: np.ndarray | None = None,
        init_clock_m: dict[str, float] | None = None,
    ) -> Estimate:
        """Predict to this epoch and update with its measurements; returns the filtered state."""
        init_clock_m = init_clock_m or {}
        if self.x is None:
            if init_pos_ecef_m is None:
                raise ValueError("the first EKF epoch needs a first fix")
            self.systems = list(prs.systems)
            n = 7 + len(self.systems)
            self.x = np.zeros(n)
            self.x[:3] = init_pos_ecef_m
            for s in self.systems:
                self.x[self._bias_index(s)] = init_clock_m.get(s, 0.0)
            self.P = np.diag([100.0] * 3 + [25.0] * 3 + [1e4] * len(self.systems) + [1e4])
        else:
            dt = prs.time - self._t_prev
            self._predict(dt)
        for s in prs.systems:
            if s not in self.systems:
                self._add_system(s, init_clock_m.get(s, self._clock_guess(prs, s)))
        self._t_prev = prs.time
        self._update_pseudoranges(prs)
        if np.any(np.isfinite(prs.doppler_hz)):
            self._update_doppler(prs)
        pos = self.x[:3].copy()
        sig = sigma_enu(self.P[:3, :3], pos)
        clocks = {s: float(self.x[self._bias_index(s)]) for s in self.systems}
        return Estimate(prs.time, pos, self.x[3:6].copy(), sig, clocks, len(prs))

    def _predict(self, dt: float) -> None:
        c = self.cfg
        n = self.x.shape[0]
        Fm = np.eye(n)
        Fm[:3, 3:6] = np.eye(3) * dt
        for s in self.systems:
            Fm[self._bias_index(s), self._drift_index] = dt
        Q = np.zeros((n, n))
        q = c.accel_psd_m2s3
        Q[:3, :3] = np.eye(3) * q * dt**3 / 3
        Q[:3, 3:6] = Q[3:6, :3] = np.eye(3) * q * dt**2 / 2
        Q[3:6, 3:6] = np.eye(3) * q * dt
        for s in self.systems:
            Q[self._bias_index(s), self._bias_index(s)] = c.clock_bias_psd_m2s * dt
        Q[-1, -1] = c.clock_drift_psd_m2s3 * dt
        self.x = Fm @ self.x
        self.P = Fm @ self.P @ Fm.T + Q

    def _clock_guess(self, prs: PseudorangeSet, s: str) -> float:
        m = prs.system == s
        rng = np.linalg.norm(prs.sat_pos_ecef_m[m] - self.x[:3], axis=1)
        return float(
            np.median(
                prs.pseudorange_m[m]
                - rng
                + SPEED_OF_LIGHT * (prs.sat_clock_s[m] - prs.clock_tag_offset_s)
            )
        )

    def _update_pseudoranges(self, prs: PseudorangeSet) -> None:
        n = self.x.shape[0]
        pos = self.x[:3]
        sat = prs.sat_pos_ecef_m
        los = sat - pos
        rng = np.linalg.norm(los, axis=1)
        sag = OMEGA_E * (sat[:, 0] * pos[1] - sat[:, 1] * pos[0]) / SPEED_OF_LIGHT
        bias = np.array([self.x[self._bias_index(s)] for s in prs.system])
        pred = rng + sag + bias - SPEED_OF_LIGHT * (prs.sat_clock_s - prs.clock_tag_offset_s)
        H = np.zeros((len(prs), n))
        H[:, :3] = -los / rng[:, None]
        for i, s in enumerate(prs.system):
            H[i, self._bias_index(s)] = 1.0
        innov = prs.pseudorange_m - pred
        R = np.diag(prs.sigma_m**2)
        keep = np.ones(len(prs), bool)
        gate = self.cfg.innovation_gate_sigma
        if gate > 0:
            S_diag = np.einsum("ij,jk,ik->i", H, self.P, H) + prs.sigma_m**2
            keep = np.abs(innov) <= gate * np.sqrt(S_diag)
            if keep.sum() < 4:
                keep[:] = True
        H, innov, R = H[keep], innov[keep], R[np.ix_(keep, keep)]
        self._kalman(H, innov, R)

    def _update_doppler(self, prs: PseudorangeSet) -> None:
        m = np.isfinite(prs.doppler_hz) & np.isfinite(prs.doppler_sigma_mps)
        if m.sum() < 4:
            return
        n = self.x.shape[0]
        los = prs.sat_pos_ecef_m[m] - self.x[:3]
        u = los / np.linalg.norm(los, axis=1)[:, None]
        rr = -prs.wavelength_m[m] * prs.doppler_hz[m]
        pred = (
            np.einsum("ij,ij->i", u, prs.sat_vel_ecef_mps[m] - self.x[3:6])
            + self.x[-1]
            - SPEED_OF_LIGHT * prs.sat_clock_drift_sps[m]
        )
        H = np.zeros((int(m.sum()), n))
        H[:, 3:6] = -u
        H[:, -1] = 1.0
        self._kalman(H, rr - pred, np.diag(prs.doppler_sigma_mps[m] ** 2))

    def _kalman(self, H: np.ndarray, innov: np.ndarray, R: np.ndarray) -> None:
        S = H @ self.P @ H.T + R
        K = np.linalg.solve(S, H @ self.P).T
        self.x = self.x + K @ innov
        I_KH = np.eye(self.x.shape[0]) - K @ H
        self.P = I_KH @ self.P @ I_KH.T + K @ R @ K.T  # Joseph form
