"""Gymnasium environments that misbehave, one id per failure mode, for lowdim's adapter
checks (tests/test_hostile_envs.py): ``lowdim --import lowdim_hostile_gym ... --env
gym:lowdimbad/<Mode>-v0``. Each is a fine 3-d point until step ``AT`` (or its reset), where
it does the one thing wrong its name says."""

import gymnasium
import numpy as np

AT = 4  # the step at which a step's failure mode strikes (1-based)


class Fine(gymnasium.Env):
    observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (3,), np.float64)
    action_space = gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float64)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        self.state = self.np_random.uniform(-0.1, 0.1, size=3)
        return self.observe(), {}

    def observe(self):
        return self.state.copy()

    def reward(self):
        return 1.0

    def step(self, action):
        self.t += 1
        self.state = 0.9 * self.state + 0.1 * float(action[0])
        return self.observe(), self.reward(), False, False, {}


class NanReset(Fine):
    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.full(3, np.nan), {}


class NanStep(Fine):
    def observe(self):
        return np.full(3, np.nan) if getattr(self, "t", 0) >= AT else self.state.copy()


class InfReward(Fine):
    def reward(self):
        return float("inf") if self.t >= AT else 1.0


class RaisesInStep(Fine):
    def step(self, action):
        if self.t + 1 >= AT:
            raise RuntimeError("the simulator lost its licence")
        return super().step(action)


class RaisesInReset(Fine):
    def reset(self, *, seed=None, options=None):
        raise KeyError("no such level")


class DictObs(Fine):
    def observe(self):
        return {"position": self.state[:2].copy(), "velocity": self.state[2:].copy()}


class TupleObs(Fine):  # a Tuple space's observation, under a declared Box
    def observe(self):
        return (self.state[:2].copy(), self.state[2:].copy())


class DictSpace(Fine):  # declared as a Dict space: refused from the spaces alone
    observation_space = gymnasium.spaces.Dict(
        {"position": gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float64)}
    )


class ArrayReward(Fine):
    def reward(self):
        return np.array([1.0, 2.0])


class SizeOneReward(Fine):  # allowed: one real number in an array
    def reward(self):
        return np.array([1.0])


class StringReward(Fine):
    def reward(self):
        return "1.0"


class ComplexObs(Fine):
    def observe(self):
        return self.state.astype(np.complex128) * (1 + 1j)


class WrongShape(Fine):
    def observe(self):
        return np.concatenate([self.state, [0.0]])  # 4 numbers, declared 3


class RowShape(Fine):  # (1, 3) where (3,) is declared
    def observe(self):
        return self.state.reshape(1, 3).copy()


class TextTerminated(Fine):
    def step(self, action):
        obs, reward, _, truncated, info = super().step(action)
        return obs, reward, "no", truncated, info


class OldStepApi(Fine):  # gym's four values, not Gymnasium's five
    def step(self, action):
        obs, reward, terminated, _, info = super().step(action)
        return obs, reward, terminated, info


class OldResetApi(Fine):  # the observation alone, not (observation, info)
    def reset(self, *, seed=None, options=None):
        return super().reset(seed=seed)[0]


class ExitsInStep(Fine):  # a plugin env must not end lowdim with its own exit code
    def step(self, action):
        raise SystemExit(0)


class FailsLater(Fine):
    """Fine for its first two episodes, raises in the third: a run stopped after epochs."""

    episodes = 0

    def reset(self, *, seed=None, options=None):
        self.episodes += 1
        return super().reset(seed=seed)

    def step(self, action):
        if self.episodes > 2:
            raise FloatingPointError("the integrator diverged")
        return super().step(action)


class OutOfBox(Fine):  # allowed: finite, right shape; the passive checker would warn
    observation_space = gymnasium.spaces.Box(-0.01, 0.01, (3,), np.float32)


MODES = {
    cls.__name__: cls
    for cls in (
        NanReset, NanStep, InfReward, RaisesInStep, RaisesInReset, DictObs, TupleObs,
        DictSpace, ArrayReward, SizeOneReward, StringReward, ComplexObs, WrongShape, RowShape,
        TextTerminated, OldStepApi, OldResetApi, ExitsInStep, FailsLater, OutOfBox, Fine,
    )
}  # fmt: skip
for _name, _cls in MODES.items():
    gymnasium.register(f"lowdimbad/{_name}-v0", entry_point=_cls, max_episode_steps=1000)
