#!/usr/bin/env python3
"""Golden reference for boxtrack's estimator: filterpy's UnscentedKalmanFilter +
MerweScaledSigmaPoints on the paper's flat target model, fed the stream that
`tests/estimator_golden.rs` wrote.

Usage: filterpy_ukf.py IN OUT

IN (text, one record per line, whitespace-separated floats after a keyword):
  params alpha beta kappa fx fy cu cv area_m2 area_mode x3_min gate adaptive window_n floor_rel ceil_rel ref_dt
  q0 <9>                   Q0 per reference step (diagonal)
  rrc <3>                  camera-position variances
  x0 <9> / P0 <81>         the belief after initialisation (row-major)
  step dt R0<9> w<3> vc<3> R1<9> rc<3> nbox z_box<nbox> r_box<nbox>
OUT: one line per step: x<9> P<81> q<9> fusion nis Pprior_diag<9>
  fusion: 0 camera position only, 1 box fused, 2 box rejected by the gate; nis: box rows (nan without box)

Everything the filter does is filterpy's (sigma points, transforms, the update with a
per-call z size, R and hx). What is replicated here, as boxtrack defines it:
  - the process model: paper eq. `dynamic`, RK4 over dt, with R_ne(t) = R0 exp([w]x t)
  - the measurement: [u, v, a = A fx fy x3 |x3| (or sqrt(A fx fy) x3), r_q - R1 [x1, x2, 1]/max(x3, x3_min)]
  - the NIS gate on the box rows (from filterpy's own unscented_transform)
  - adaptive Q: D = P+ + (K y)(K y)^T - S_pred (diagonal; S_pred = P_prior - Q, filterpy's
    predict adds Q last), per reference step, mean of the last N samples, |.|, clipped
    to [floor, ceil] x Q0, Q0 until N samples
"""
import math
import sys
from collections import deque

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
from filterpy.kalman.unscented_transform import unscented_transform

MAX_SUBSTEP_S = 0.05
MAX_SUBSTEPS = 10


def skew(w):
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def rot_exp(w):
    """Rodrigues: exp([w]x)."""
    th = math.sqrt(float(np.dot(w, w)))
    if th < 1e-300:
        return np.eye(3)
    k = skew(w / th)
    return np.eye(3) + math.sin(th) * k + (1.0 - math.cos(th)) * (k @ k)


def derivative(x, vq_e, vc_e, w):
    x1, x2, x3 = x[0], x[1], x[2]
    wx, wy, wz = w
    z1 = wz * x2 - wy - wy * x1 * x1 + wx * x1 * x2
    z2 = -wz * x1 + wx + wx * x2 * x2 - wy * x1 * x2
    e1 = (vc_e[2] * x1 - vc_e[0]) * x3
    e2 = (vc_e[2] * x2 - vc_e[1]) * x3
    d = np.zeros(9)
    d[0] = vq_e[0] * x3 - vq_e[2] * x1 * x3 + z1 + e1
    d[1] = vq_e[1] * x3 - vq_e[2] * x2 * x3 + z2 + e2
    d[2] = -vq_e[2] * x3 * x3 + vc_e[2] * x3 * x3 - (wy * x1 - wx * x2) * x3
    d[3:6] = x[6:9]
    return d


def stages(dt, R0, w, vc):
    n = min(max(math.ceil(dt / MAX_SUBSTEP_S), 1), MAX_SUBSTEPS)
    h = dt / n
    R_en = [(R0 @ rot_exp(w * (0.5 * h * k))).T for k in range(2 * n + 1)]
    return n, h, R_en, [R @ vc for R in R_en]


def fx(x, dt, st, w):
    n, h, R_en, vc_e = st
    x = np.array(x, dtype=float)
    for s in range(n):
        a, m, b = 2 * s, 2 * s + 1, 2 * s + 2
        f = lambda k, y: derivative(y, R_en[k] @ y[6:9], vc_e[k], w)
        k1 = f(a, x)
        k2 = f(m, x + k1 * (0.5 * h))
        k3 = f(m, x + k2 * (0.5 * h))
        k4 = f(b, x + k3 * h)
        x = x + (k1 + (k2 + k3) * 2.0 + k4) * (h / 6.0)
    return x


class Model:
    def __init__(self, p):
        (self.fx, self.fy, self.cu, self.cv, self.area_m2, area_mode, self.x3_min) = p[3:10]
        self.sqrt_area = int(area_mode) == 1
        self.k = self.area_m2 * self.fx * self.fy

    def box(self, x):
        a = math.sqrt(self.k) * x[2] if self.sqrt_area else self.k * x[2] * abs(x[2])
        return np.array([self.fx * x[0] + self.cu, self.fy * x[1] + self.cv, a])

    def rc(self, x, R1):
        x3g = max(x[2], self.x3_min)
        return x[3:6] - R1 @ (np.array([x[0], x[1], 1.0]) / x3g)

    def h6(self, x, R1):
        return np.concatenate([self.box(x), self.rc(x, R1)])


def floats(tokens):
    return np.array([float(t) for t in tokens])


class Replay:
    """filterpy on a trace, one step at a time."""

    def __init__(self, rec, gate=True):
        p = rec["params"]
        alpha, beta, kappa = p[0:3]
        self.model = Model(p)
        self.gate, self.adaptive, self.window_n = p[10], int(p[11]), int(p[12])
        self.floor_rel, self.ceil_rel, self.ref_dt = p[13], p[14], p[15]
        self.use_gate = gate
        self.q0 = rec["q0"]
        self.r_rc = np.diag(rec["rrc"])
        points = MerweScaledSigmaPoints(9, alpha=alpha, beta=beta, kappa=kappa)
        self.ukf = UnscentedKalmanFilter(dim_x=9, dim_z=6, dt=0.02, hx=self.model.h6, fx=fx, points=points)
        self.ukf.x = rec["x0"].copy()
        self.ukf.P = rec["P0"].reshape(9, 9).copy()
        self.window = deque(maxlen=self.window_n)

    def q_now(self):
        if not self.adaptive or len(self.window) < self.window_n:
            return self.q0.copy()
        est = np.abs(np.mean(np.array(self.window), axis=0))
        return np.clip(est, self.floor_rel * self.q0, self.ceil_rel * self.q0)

    def step(self, s):
        """One step; returns (q used, fusion code, nis)."""
        ukf, model = self.ukf, self.model
        dt = s[0]
        R0 = s[1:10].reshape(3, 3)
        w = s[10:13]
        vc = s[13:16]
        R1 = s[16:25].reshape(3, 3)
        rc = s[25:28]
        nbox = int(s[28])
        z_box = s[29:29 + nbox]
        r_box = s[29 + nbox:29 + 2 * nbox]

        q = self.q_now()
        ukf.Q = np.diag(q * (dt / self.ref_dt))
        ukf.predict(dt=dt, fx=fx, st=stages(dt, R0, w, vc), w=w)
        spread_diag = np.diag(ukf.P - ukf.Q)
        self.prior_diag = np.diag(ukf.P).copy()

        fusion, nis = 0, float("nan")
        if nbox == 3:
            R6 = np.diag(np.concatenate([r_box, np.diag(self.r_rc)]))
            fusion = 1
            if self.use_gate:
                sig_h = np.array([model.h6(x, R1) for x in ukf.sigmas_f])
                zp, S = unscented_transform(sig_h, ukf.Wm, ukf.Wc, R6)
                y = z_box - zp[:3]
                nis = float(y @ np.linalg.solve(S[:3, :3], y))
                fusion = 1 if nis <= self.gate else 2
        if fusion == 1:
            ukf.update(np.concatenate([z_box, rc]), R=R6, hx=model.h6, R1=R1)
            dx = ukf.K @ ukf.y
            if self.adaptive:
                self.window.append((np.diag(ukf.P) + dx * dx - spread_diag) * (self.ref_dt / dt))
        else:
            ukf.update(rc, R=self.r_rc, hx=model.rc, R1=R1)
        return q, fusion, nis


def read_trace(path):
    lines = [l.split() for l in open(path) if l.strip() and not l.startswith("#")]
    rec = {l[0]: floats(l[1:]) for l in lines if l[0] != "step"}
    steps = [floats(l[1:]) for l in lines if l[0] == "step"]
    return rec, steps


def main(path_in, path_out):
    rec, steps = read_trace(path_in)
    r = Replay(rec)
    out = []
    for s in steps:
        q, fusion, nis = r.step(s)
        u = r.ukf
        out.append(" ".join(repr(float(v)) for v in [*u.x, *u.P.ravel(), *q, fusion, nis, *r.prior_diag]))
    with open(path_out, "w") as f:
        f.write("\n".join(out) + "\n")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: filterpy_ukf.py IN OUT")
    main(sys.argv[1], sys.argv[2])
