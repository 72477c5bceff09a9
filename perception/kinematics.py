"""Boom/arm/bucket kinematics of KINEMATICS.md (corrected paper eqs. 1-13), vectorised over poses.

Angles are CCW positive in the boom plane (x forward, z up, origin at the boom foot pin F):
theta_b of the boom chord from +x, theta_a of the arm chord from the boom chord, theta_k of the
bucket chord from the arm chord. Strokes are LVDT strokes, 0 at full retraction, in m.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from perception.contract import CYLINDERS
from perception.machine import Machine


def _ang(v: np.ndarray) -> float:
    return float(np.arctan2(v[1], v[0]))


def _law_cos(a: float, b: float, c: np.ndarray) -> np.ndarray:
    """Angle opposite side c in a triangle with sides a, b, c (NaN outside the triangle inequality)."""
    with np.errstate(invalid="ignore"):
        return np.arccos((a * a + b * b - c * c) / (2.0 * a * b))


def _side(a: float, b: float, gamma: np.ndarray) -> np.ndarray:
    return np.sqrt(a * a + b * b - 2.0 * a * b * np.cos(gamma))


def _as_n3(x: np.ndarray, what: str) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim == 1 and a.shape[0] == 3:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{what}: expected an (N, 3) array, got shape {np.shape(x)}")
    return a


@dataclass(frozen=True)
class Linkage:
    """Planar linkage constants derived from the pin table (nothing here is typed in by hand)."""
    FB: float
    FG: float
    C_B: float
    HC: float
    CK: float
    C_A: float
    LN: float
    NM: float
    ND: float
    MQ: float
    DQ: float
    lam: float      # angle of N->L from N->D in the arm frame (pi - beta_k)
    zeta: float     # direction of D->N in the arm frame
    alpha_k: float  # angle of D->Q from D->T in the bucket frame
    boom_c: np.ndarray
    arm_d: np.ndarray
    bucket_t: np.ndarray
    boom_foot: np.ndarray
    l0: np.ndarray
    stroke_max: np.ndarray
    limits: np.ndarray  # (3, 2) joint limits, rad

    @classmethod
    def default(cls) -> "Linkage":
        """The twin's machine, read from models/machine.yaml."""
        return cls.from_machine(Machine.load())

    @classmethod
    def from_file(cls, path: str | Path) -> "Linkage":
        """A machine described by a parameter YAML of the same layout."""
        return cls.from_machine(Machine.load(path))

    @classmethod
    def from_machine(cls, m: Machine) -> "Linkage":
        pin = m.pin
        F, B = pin("base", "F"), pin("base", "B")
        G, H, C = pin("boom", "G"), pin("boom", "H"), pin("boom", "C")
        K, L, N, D = pin("arm", "K"), pin("arm", "L"), pin("arm", "N"), pin("arm", "D")
        M = pin("side_link", "M") - pin("side_link", "N")
        Qb = pin("bucket_link", "Q") - pin("bucket_link", "M")
        Q, T = pin("bucket", "Q"), pin("bucket", "T")
        ca = pin("arm", "C")
        lim = np.radians([m.joint_limits_deg[k] for k in CYLINDERS])
        nd = D - N
        return cls(
            FB=float(np.linalg.norm(B - F)), FG=float(np.linalg.norm(G - F)),
            C_B=_ang(B - F) - _ang(G - F),
            HC=float(np.linalg.norm(H - C)), CK=float(np.linalg.norm(K - ca)),
            C_A=_ang(H - C) - _ang(K - ca),
            LN=float(np.linalg.norm(L - N)), NM=float(np.linalg.norm(M)), ND=float(np.linalg.norm(nd)),
            MQ=float(np.linalg.norm(Qb)), DQ=float(np.linalg.norm(Q)),
            lam=_ang(L - N) - _ang(nd), zeta=_ang(N - D), alpha_k=_ang(Q) - _ang(T),
            boom_c=C - F, arm_d=D - ca, bucket_t=T,
            boom_foot=m.boom_foot.copy(),
            l0=m.cylinder_array("l0"),
            stroke_max=m.cylinder_array("stroke_max"),
            limits=lim,
        )

    # --- stroke <-> angle -------------------------------------------------------------------------
    def joint_angles(self, strokes: np.ndarray) -> np.ndarray:
        """(N,3) LVDT strokes [boom, arm, bucket] in m -> (N,3) joint angles [theta_b, theta_a, theta_k], rad."""
        s = _as_n3(strokes, "strokes")
        lb, la, lk = (self.l0 + s).T
        th_b = _law_cos(self.FB, self.FG, lb) + self.C_B                       # (1), (2')
        th_a = self.C_A - _law_cos(self.HC, self.CK, la)                       # (3), (4')
        mnd = self.lam - _law_cos(self.LN, self.NM, lk)                        # (5'), (6')
        k1 = _side(self.NM, self.ND, mnd)                                      # (7')
        alpha = np.pi - np.arctan2(self.NM * np.sin(mnd), self.NM * np.cos(mnd) - self.ND)  # (8') sign-safe
        beta = _law_cos(k1, self.DQ, np.full_like(k1, self.MQ))               # (9)
        mu = alpha + beta                                                      # (10)
        th_k = self.zeta - mu - self.alpha_k                                   # (11)
        th_k = (th_k + np.pi) % (2 * np.pi) - np.pi
        return np.stack([th_b, th_a, th_k], axis=1)

    def strokes(self, angles: np.ndarray) -> np.ndarray:
        """(N,3) joint angles in rad -> (N,3) LVDT strokes in m (the exact inverse of joint_angles)."""
        q = _as_n3(angles, "angles")
        th_b, th_a, th_k = q.T
        lb = _side(self.FB, self.FG, th_b - self.C_B)
        la = _side(self.HC, self.CK, self.C_A - th_a)
        mu = self.zeta - self.alpha_k - th_k
        k2 = _side(self.ND, self.DQ, mu)
        dnq = np.arctan2(self.DQ * np.sin(mu), self.ND - self.DQ * np.cos(mu))
        qnm = _law_cos(self.NM, k2, np.full_like(k2, self.MQ))
        lk = _side(self.LN, self.NM, self.lam - (dnq + qnm))
        return np.stack([lb, la, lk], axis=1) - self.l0

    # --- positions --------------------------------------------------------------------------------
    @staticmethod
    def _rot(th: np.ndarray, v: np.ndarray) -> np.ndarray:
        c, s = np.cos(th), np.sin(th)
        return np.stack([c * v[0] - s * v[1], s * v[0] + c * v[1]], axis=-1)

    def tip(self, angles: np.ndarray) -> np.ndarray:
        """(N,3) joint angles -> (N,2) bucket tip T in the boom plane (x forward, z up, origin F), m."""
        q = _as_n3(angles, "angles")
        a1, a2, a3 = q[:, 0], q[:, 0] + q[:, 1], q.sum(axis=1)
        return self._rot(a1, self.boom_c) + self._rot(a2, self.arm_d) + self._rot(a3, self.bucket_t)

    def wrist(self, angles: np.ndarray) -> np.ndarray:
        """(N,3) joint angles -> (N,2) bucket pivot D in the boom plane, m."""
        q = _as_n3(angles, "angles")
        return self._rot(q[:, 0], self.boom_c) + self._rot(q[:, 0] + q[:, 1], self.arm_d)

    def plane_to_world(self, xz: np.ndarray, swing: np.ndarray) -> np.ndarray:
        """(N,2) boom-plane points and (N,) swing angles in rad -> (N,3) points in `world`, m."""
        xz = np.atleast_2d(np.asarray(xz, dtype=float))
        sw = np.broadcast_to(np.asarray(swing, dtype=float), (len(xz),))
        r = self.boom_foot[0] + xz[:, 0]
        y = self.boom_foot[1]
        c, s = np.cos(sw), np.sin(sw)
        return np.stack([c * r - s * y, s * r + c * y, self.boom_foot[2] + xz[:, 1]], axis=1)

    def bucket_pose(self, angles: np.ndarray, swing: np.ndarray) -> np.ndarray:
        """(N,3) joint angles and (N,) swing angles in rad -> (N,4,4) bucket body frame (origin at pin D, the
        CAD mesh's frame) -> `world`: the hinge turns the bucket chord by the summed angle about -y."""
        return self.link_pose("bucket", angles, swing)

    def link_pose(self, link: str, angles: np.ndarray, swing: np.ndarray) -> np.ndarray:
        """(N,4,4) body frame -> `world` of link "boom" (origin at pin F), "arm" (pin C) or "bucket" (pin D), from
        (N,3) joint angles and (N,) swing angles in rad: Rz(swing) Ry(-summed angle), as the MJCF's bodies."""
        q = _as_n3(angles, "angles")
        sw = np.broadcast_to(np.asarray(swing, dtype=float), (len(q),))
        k = {"boom": 1, "arm": 2, "bucket": 3}.get(link)
        if k is None:
            raise ValueError(f"link_pose: unknown link '{link}' (boom, arm or bucket)")
        a = q[:, :k].sum(axis=1)
        origin = (np.zeros((len(q), 2)), self._rot(q[:, 0], self.boom_c), self.wrist(q))[k - 1]
        c, s, cz, sz = np.cos(a), np.sin(a), np.cos(sw), np.sin(sw)
        T = np.zeros((len(q), 4, 4))
        # Rz(swing) @ Ry(-a)
        T[:, 0, 0], T[:, 0, 1], T[:, 0, 2] = cz * c, -sz, -cz * s
        T[:, 1, 0], T[:, 1, 1], T[:, 1, 2] = sz * c, cz, -sz * s
        T[:, 2, 0], T[:, 2, 1], T[:, 2, 2] = s, 0.0, c
        T[:, :3, 3] = self.plane_to_world(origin, sw)
        T[:, 3, 3] = 1.0
        return T

    def passive_angles(self, angles: np.ndarray) -> np.ndarray:
        """(N,3) joint angles, rad -> (N,2) hinge angles of the bucket's four-bar, rad: the side link's against
        the arm and the bucket link's against the side link (the MJCF's side_link and bucket_link joints)."""
        q = _as_n3(angles, "angles")
        lk = self.l0[2] + self.strokes(q)[:, 2]
        # the side link's direction N->M in the arm frame, as joint_angles closes the loop: from N->D by mnd
        psi = self.zeta - np.pi + self.lam - _law_cos(self.LN, self.NM, lk)
        n = self.arm_d + self.ND * np.array([np.cos(self.zeta), np.sin(self.zeta)])
        m = n + self.NM * np.stack([np.cos(psi), np.sin(psi)], axis=1)
        aq = self.alpha_k + _ang(self.bucket_t)
        qb = self.arm_d + self.DQ * np.stack([np.cos(q[:, 2] + aq), np.sin(q[:, 2] + aq)], axis=1)
        phi = np.arctan2(qb[:, 1] - m[:, 1], qb[:, 0] - m[:, 0]) - psi
        wrap = lambda a: (a + np.pi) % (2 * np.pi) - np.pi  # noqa: E731
        return np.stack([wrap(psi), wrap(phi)], axis=1)

    def tip_world(self, angles: np.ndarray, swing: np.ndarray) -> np.ndarray:
        """(N,3) joint angles and (N,) swing angles in rad -> (N,3) tip positions in `world`, m."""
        return self.plane_to_world(self.tip(angles), swing)

    # --- inverse kinematics (for planning) --------------------------------------------------------
    def angles_from_tip(self, tip: np.ndarray, bucket_angle: np.ndarray) -> np.ndarray:
        """(N,2) tip in the boom plane and (N,) absolute bucket chord angle in rad -> (N,3) angles (NaN if unreachable)."""
        tip = np.atleast_2d(np.asarray(tip, dtype=float))
        phi = np.broadcast_to(np.asarray(bucket_angle, dtype=float), (len(tip),))
        d = tip - self._rot(phi, self.bucket_t)
        l2, l3 = float(np.linalg.norm(self.boom_c)), float(np.linalg.norm(self.arm_d))
        r = np.linalg.norm(d, axis=1)
        th_a = -(np.pi - _law_cos(l2, l3, r))  # elbow-down branch: the arm folds under the boom
        th_b = np.arctan2(d[:, 1], d[:, 0]) - np.arctan2(l3 * np.sin(th_a), l2 + l3 * np.cos(th_a))
        th_k = phi - th_b - th_a
        th_k = (th_k + np.pi) % (2 * np.pi) - np.pi
        return np.stack([th_b, th_a, th_k], axis=1)

    def within_limits(self, angles: np.ndarray) -> np.ndarray:
        """(N,3) angles -> (N,) bool: every joint inside its range and every stroke inside [0, stroke_max]."""
        q = _as_n3(angles, "angles")
        s = self.strokes(q)
        ok = np.all((q >= self.limits[:, 0]) & (q <= self.limits[:, 1]), axis=1)
        return ok & np.all((s >= -1e-9) & (s <= self.stroke_max + 1e-9), axis=1) & np.all(np.isfinite(s), axis=1)
