"""Small stand-ins for lowdim.envs used by the ARS and training tests (no MuJoCo).

``LinearQuadratic`` is x' = A x + B u + noise with reward -(x'Qx + u'Ru): its best linear
feedback is the LQR gain, a known optimum for ARS to converge to. ``lq_rollout`` follows
``lowdim.envs.rollout``'s signature and returns the same fields.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np
import scipy.linalg


@dataclass
class LinearQuadratic:
    nsim: int
    A: np.ndarray = field(default_factory=lambda: np.array([[1.0, 0.1], [0.0, 1.0]]))
    B: np.ndarray = field(default_factory=lambda: np.array([[0.005], [0.1]]))
    Q: np.ndarray = field(default_factory=lambda: np.eye(2))
    R: np.ndarray = field(default_factory=lambda: np.array([[0.1]]))
    init_std: float = 0.3
    process_std: float = 0.01
    nan_after_norm: float = np.inf  # reward becomes NaN once |W| exceeds this (divergence tests)

    @property
    def obs_dim(self) -> int:
        return self.A.shape[0]

    @property
    def act_dim(self) -> int:
        return self.B.shape[1]

    def lqr_gain(self) -> np.ndarray:
        """K of the infinite-horizon LQR: u = -K x is the optimal linear feedback."""
        P = scipy.linalg.solve_discrete_are(self.A, self.B, self.Q, self.R)
        return np.linalg.solve(self.R + self.B.T @ P @ self.B, self.B.T @ P @ self.A)


def lq_rollout(env, W, b, mean, std, *, steps, rng, record_states=False, init=None, **_):
    W = np.asarray(W, dtype=np.float64)
    P = W.shape[0] if W.ndim == 3 else (env.nsim if init is None else len(init))
    W = np.broadcast_to(W, (P, env.act_dim, env.obs_dim))
    b = np.broadcast_to(b, (P, env.act_dim))
    x = rng.normal(0.0, env.init_std, (P, env.obs_dim)) if init is None else init.copy()
    states = np.empty((P, steps, env.obs_dim))
    returns = np.zeros(P)
    for t in range(steps):
        states[:, t] = x
        z = (x - mean) / std
        u = np.clip(np.einsum("pij,pj->pi", W, z) + b, -1.0, 1.0)
        cost = np.einsum("pi,ij,pj->p", x, env.Q, x) + np.einsum("pi,ij,pj->p", u, env.R, u)
        returns -= cost
        x = x @ env.A.T + u @ env.B.T + rng.normal(0.0, env.process_std, x.shape)
    big = np.abs(W).reshape(P, -1).max(axis=1) > env.nan_after_norm
    returns[big] = np.nan
    return SimpleNamespace(
        returns=returns,
        lengths=np.full(P, steps),
        terminated=np.zeros(P, dtype=bool),
        states=states if record_states else None,
        final_x=np.zeros(P),
        steps_taken=P * steps,
    )


def test_a_post_that_trains_under_noise_gets_it_on_every_rollout_and_others_get_none():
    """``lower-mesh-noisy`` (paper Section 4's suggestion) asks the rollout for Table 2's noise;
    every other built-in post trains noiselessly, as the paper did."""
    from lowdim.ars import ARSConfig, ars_epoch, epoch_rng
    from lowdim.policy import LinearPolicy
    from lowdim.postprocess import make_postprocessor, postprocessor_names
    from lowdim.profile import TABLE2_ACTION_STD, TABLE2_OBS_STD

    env = LinearQuadratic(nsim=4)
    seen: list[dict] = []

    def recording_rollout(*args, **kw):
        seen.append({k: kw[k] for k in ("action_std", "obs_std") if k in kw})
        return lq_rollout(*args, **kw)

    config = ARSConfig(directions=2, top=1, rollout_steps=300, transient=10)
    for name in postprocessor_names():
        seen.clear()
        policy = LinearPolicy.zeros(env.obs_dim, env.act_dim)
        post = make_postprocessor(name)
        ars_epoch(policy, env, post, config, epoch_rng(0, 0), rollout_fn=recording_rollout)
        want = {"action_std": TABLE2_ACTION_STD, "obs_std": TABLE2_OBS_STD}
        assert seen == [want if name == "lower-mesh-noisy" else {}], name
