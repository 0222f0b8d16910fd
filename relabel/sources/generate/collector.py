"""Data the way D4RL and the paper made it: the replay buffer of an online learner.

``collect_replay`` trains stable-baselines3's SAC from scratch on a gymnasium env (its reward
is the one the learner sees: a dense, shaped reward) and keeps every transition the learner
collected, in order, until a stop rule holds or the row budget is spent. ``rollout_policy``
rolls out a saved learner (the paper's "medium" data: the learner's policy at the stop).

What the collector is told, so that the same code serves any env:

- ``make_env()``: a new env; its ``reward`` is what SAC learns from.
- ``record(info)``: the per-step values to keep from an info dict (e.g. the binary success of
  every task), ``{name: scalar or array}``; they are stored with T + 1 rows per episode, row 0
  from the reset's info, as Minari stores infos.
- ``StopRule``: every ``every`` environment steps (at the next episode end) the deterministic
  policy plays ``episodes`` evaluation episodes in a fresh env (seeds ``EVAL_SEED + i``); the
  collection stops once the mean of ``metric`` reaches ``threshold``. ``metric`` is
  ``"success"`` (``info["success"]`` true at any step, the project's evaluator's rule) or
  ``"return"`` (undiscounted).

Resuming: every ``checkpoint_every`` environment steps, at an episode end, the learner (SAC's
own ``save`` and ``save_replay_buffer``), every RNG the run draws from (torch, numpy's global
generator that SAC's buffer samples with, the env's generator as it was before its last reset)
and the episodes so far are written under ``state_dir`` (each file to a temp name, then
renamed; ``state.json`` last). A killed collection started again with the same arguments
continues from the last checkpoint and makes the same bytes as one that was never stopped, on
the same machine and torch thread count (torch's CPU kernels are deterministic there; a
different thread count or CPU may change float rounding in the learner's updates).
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import pickle
import random
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from relabel.writers import write_bytes

EVAL_SEED = 10_000
STATE_VERSION = 1
INSTALL_HINT = "the online collector needs stable-baselines3: pip install 'relabel[collect]'"


@dataclass(frozen=True)
class StopRule:
    """When the learner counts as done (see the module docstring)."""

    every: int = 5000
    episodes: int = 10
    threshold: float | None = 0.5  # None: never stop before the row budget
    metric: str = "success"

    def reached(self, value: float) -> bool:
        return self.threshold is not None and value >= self.threshold


@dataclass(frozen=True)
class SACSettings:
    """SAC's settings: stable-baselines3's defaults except where noted."""

    learning_starts: int = 1000  # uniform random actions first (sb3: 100)
    batch_size: int = 256
    net: tuple[int, ...] = (256, 256)
    learning_rate: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005


@dataclass
class Episode:
    """One episode of collected data (T steps).

    Attributes:
        observations: (T + 1, obs_dim) float64, the reset's observation first.
        actions: (T, act_dim) float32.
        rewards: (T,) float32, the reward the learner saw.
        terminations: (T,) bool.
        truncations: (T,) bool.
        infos: name -> (T + 1, ...) arrays from ``record``.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray
    infos: dict[str, np.ndarray]


@dataclass
class Collection:
    """What a collection made: its episodes in order and the learner's curve."""

    episodes: list[Episode]
    curve: list[dict[str, float]]  # {"steps", "success", "return"} per evaluation
    stop: str  # "rule" (the stop rule held) or "budget" (the row budget ran out)
    steps: int = 0
    seconds: float = 0.0
    settings: dict[str, Any] = field(default_factory=dict)
    resumed_from: int = 0  # the checkpoint's step count, 0 when collected from the start


def require_sb3() -> Any:
    """Import stable_baselines3, or ``RuntimeError`` with the install command."""
    try:
        import stable_baselines3
    except ImportError as exc:  # pragma: no cover - the dev install has it
        raise RuntimeError(INSTALL_HINT) from exc
    return stable_baselines3


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run with ``n`` torch threads (the collection's bytes depend on it), then restore."""
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


class _Recorder:
    """Episodes as the learner plays them; the resumable state is plain arrays."""

    def __init__(self, record: Callable[[dict], dict[str, Any]]) -> None:
        self.record = record
        self.done: list[Episode] = []
        self._steps: list[tuple] = []
        self._start: tuple[np.ndarray, dict[str, Any]] | None = None

    def begin(self, obs: np.ndarray, info: dict) -> None:
        self._start = (np.array(obs, dtype=np.float64), self.record(info))
        self._steps = []

    @property
    def in_episode(self) -> bool:
        return self._start is not None

    def step(self, action: np.ndarray, reward: float, next_obs: np.ndarray, terminated: bool,
             truncated: bool, info: dict) -> None:
        self._steps.append((np.array(action, dtype=np.float32), float(reward),
                            np.array(next_obs, dtype=np.float64), terminated, truncated,
                            self.record(info)))

    def close_partial(self) -> None:
        if self._start is not None and self._steps:
            self._steps[-1] = (*self._steps[-1][:4], True, self._steps[-1][5])
            self.end()
        self._start = None

    def end(self) -> Episode:
        assert self._start is not None
        obs0, info0 = self._start
        actions, rewards, nexts, terms, truncs, infos = zip(*self._steps, strict=True)
        episode = Episode(
            observations=np.stack([obs0, *nexts]),
            actions=np.stack(actions),
            rewards=np.asarray(rewards, dtype=np.float32),
            terminations=np.asarray(terms, dtype=bool),
            truncations=np.asarray(truncs, dtype=bool),
            infos={k: np.stack([np.asarray(info0[k]), *[np.asarray(i[k]) for i in infos]])
                   for k in info0},
        )
        self.done.append(episode)
        self._start = None
        return episode


def evaluate_policy(model: Any, make_env: Callable[[], Any], episodes: int) -> tuple[float, float]:
    """(success rate, mean undiscounted return) of the deterministic policy, seeded episodes."""
    env = make_env()
    successes, returns = [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=EVAL_SEED + i)
        total, success, done = 0.0, False, False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, info = env.step(action)
            total += float(reward)
            success = success or bool(info.get("success", False))
            done = terminated or truncated
        successes.append(success)
        returns.append(total)
    env.close()
    return float(np.mean(successes)), float(np.mean(returns))


def _episodes_bytes(episodes: list[Episode]) -> bytes:
    arrays: dict[str, Any] = {}
    for i, ep in enumerate(episodes):
        for name in ("observations", "actions", "rewards", "terminations", "truncations"):
            arrays[f"{i}/{name}"] = getattr(ep, name)
        for k, v in ep.infos.items():
            arrays[f"{i}/info/{k}"] = v
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _load_episodes(path: Path) -> list[Episode]:
    with np.load(path) as z:
        n = len({k.split("/")[0] for k in z.files})
        out = []
        for i in range(n):
            infos = {k.split("/", 2)[2]: z[k] for k in z.files if k.startswith(f"{i}/info/")}
            fields = {name: z[f"{i}/{name}"] for name in (
                "observations", "actions", "rewards", "terminations", "truncations")}
            out.append(Episode(**fields, infos=infos))
    return out


class _Checkpoints:
    """The resumable state of one collection under ``folder``."""

    def __init__(self, folder: Path, identity: dict[str, Any]) -> None:
        self.folder = folder
        self.identity = json.loads(json.dumps(identity))  # as read back from state.json

    def load(self) -> dict[str, Any] | None:
        try:
            state = json.loads((self.folder / "state.json").read_text())
        except (OSError, ValueError):
            return None
        return state if state.get("identity") == self.identity else None

    def save(self, model: Any, recorder: _Recorder, env_rng: Any, curve: list, chunks: list,
             last_obs: np.ndarray) -> list:
        import torch

        self.folder.mkdir(parents=True, exist_ok=True)
        saved = sum(count for _, count in chunks)
        new = recorder.done[saved:]
        if new:
            name = f"episodes{len(chunks):05d}.npz"
            write_bytes(self.folder / name, _episodes_bytes(new))
            chunks = [*chunks, [name, len(new)]]
        model_zip = io.BytesIO()
        model.save(model_zip)  # sb3 writes its zip to a file object as well as to a path
        write_bytes(self.folder / "model.zip", model_zip.getvalue())
        write_bytes(self.folder / "buffer.pkl", pickle.dumps(model.replay_buffer, protocol=pickle.HIGHEST_PROTOCOL))
        rngs = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(),
                "python": random.getstate(), "env": env_rng, "last_obs": last_obs,
                "actions": model.action_space.np_random.bit_generator.state}
        write_bytes(self.folder / "rng.pkl", pickle.dumps(rngs))
        state = {"identity": self.identity, "version": STATE_VERSION, "chunks": chunks,
                 "curve": curve, "steps": int(model.num_timesteps)}
        write_bytes(self.folder / "state.json", json.dumps(state).encode())
        return chunks


class _RngAtReset(gym.Wrapper):
    """Remembers the env generator's state just before each unseeded reset (for resuming)."""

    state_before_reset: Any = None

    def reset(self, **kwargs: Any) -> Any:
        seeded = kwargs.get("seed") is not None
        self.state_before_reset = None if seeded else copy.deepcopy(self.unwrapped.np_random.bit_generator.state)
        return self.env.reset(**kwargs)


def collect_replay(
    make_env: Callable[[], Any],
    record: Callable[[dict], dict[str, Any]],
    rows: int,
    seed: int,
    stop: StopRule,
    state_dir: Path,
    sac: SACSettings | None = None,
    checkpoint_every: int = 5000,
    progress: bool = True,
    label: str = "collect",
    threads: int = 1,
) -> tuple[Collection, Any]:
    """Train SAC from scratch and keep every transition it collects (module docstring).

    Args:
        make_env: makes the env the learner plays (its reward is the learning signal).
        record: per-step values to keep from an info dict.
        rows: the row budget (environment steps).
        seed: seeds SAC, its action sampling and the env's first reset.
        stop: the stop rule.
        state_dir: where checkpoints live; a collection with the same arguments resumes there.
        sac: SAC's settings.
        checkpoint_every: environment steps between checkpoints (at episode ends).
        progress: show a progress bar (steps, last success, time left).
        label: the progress bar's text.
        threads: torch threads while collecting.

    Returns:
        The collection, and the SAC model as it was when collection stopped.
    """
    sb3 = require_sb3()
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    sac = sac or SACSettings()
    identity = {"rows": rows, "seed": seed, "stop": asdict(stop), "sac": asdict(sac),
                "checkpoint_every": checkpoint_every, "threads": threads, "label": label,
                "sb3": sb3.__version__}
    checkpoints = _Checkpoints(state_dir, identity)
    recorder = _Recorder(record)
    wrapped: list[Any] = []

    def make() -> Any:
        env = _RngAtReset(Monitor(make_env()))
        wrapped.append(env)
        return env

    with torch_threads(threads):
        vec = DummyVecEnv([make])
        state = checkpoints.load()
        curve: list[dict[str, float]] = []
        chunks: list[str] = []
        if state is None:
            model = sb3.SAC("MlpPolicy", vec, seed=seed, device="cpu", verbose=0,
                            buffer_size=max(rows, 1), learning_starts=sac.learning_starts,
                            batch_size=sac.batch_size, learning_rate=sac.learning_rate,
                            gamma=sac.gamma, tau=sac.tau,
                            policy_kwargs={"net_arch": list(sac.net)})
        else:
            model, curve, chunks = _resume(sb3, vec, wrapped[0], state, checkpoints, recorder)
        tracker = _Tracker(model, recorder, stop, make_env, checkpoints, checkpoint_every, curve,
                           chunks, wrapped[0])

        class Callback(BaseCallback):
            def _on_rollout_start(self) -> None:
                tracker.before_step(self.training_env)

            def _on_step(self) -> bool:
                return tracker.after_step(self.locals)

        started = time.perf_counter()
        resumed_from = int(model.num_timesteps)
        if resumed_from:
            label = f"{label} (resumed at {resumed_from})"
        with _progress(label, rows, progress) as bar:
            tracker.bar = bar
            bar(model.num_timesteps, curve[-1]["success"] if curve else None)
            remaining = rows - model.num_timesteps
            if remaining > 0 and not tracker.stopped:
                model.learn(total_timesteps=remaining, reset_num_timesteps=state is None,
                            callback=Callback())
        recorder.close_partial()  # a row budget that ends inside an episode truncates it
        vec.close()
    stop_kind = "rule" if tracker.stopped else "budget"
    collection = Collection(recorder.done, tracker.curve, stop_kind, int(model.num_timesteps),
                            time.perf_counter() - started, asdict(sac), resumed_from)
    return collection, model


def _resume(sb3: Any, vec: Any, env: Any, state: dict, checkpoints: _Checkpoints,
            recorder: _Recorder) -> tuple[Any, list, list]:
    import torch

    folder = checkpoints.folder
    model = sb3.SAC.load(folder / "model.zip", env=vec, device="cpu")
    with open(folder / "buffer.pkl", "rb") as f:
        model.replay_buffer = pickle.load(f)
    rngs = pickle.loads((folder / "rng.pkl").read_bytes())
    for name, _ in state["chunks"]:
        recorder.done.extend(_load_episodes(folder / name))
    # Loading re-seeds everything with the first seed (sb3's _setup_model); put back the states
    # the checkpoint saw, and reset the env as it was reset then, without a seed.
    vec._reset_seeds()
    model.action_space.np_random.bit_generator.state = rngs["actions"]
    if rngs["env"] is not None:
        env.unwrapped.np_random.bit_generator.state = rngs["env"]
        obs = vec.reset()
        if not np.array_equal(obs, rngs["last_obs"]):
            raise RuntimeError(f"{folder}: the restored environment does not start where the "
                               "checkpoint left it; remove the folder to collect from the start")
    model._last_obs = rngs["last_obs"]
    torch.set_rng_state(rngs["torch"])
    np.random.set_state(rngs["numpy"])
    random.setstate(rngs["python"])
    return model, list(state["curve"]), list(state["chunks"])


class _Tracker:
    """The callback's work: record steps, evaluate and checkpoint at episode ends."""

    def __init__(self, model: Any, recorder: _Recorder, stop: StopRule, make_env: Callable,
                 checkpoints: _Checkpoints, checkpoint_every: int, curve: list, chunks: list,
                 env: Any) -> None:
        self.model, self.recorder, self.stop, self.make_env = model, recorder, stop, make_env
        self.checkpoints, self.checkpoint_every = checkpoints, checkpoint_every
        self.curve, self.chunks, self.env = curve, chunks, env
        steps = model.num_timesteps
        self.next_eval = (steps // stop.every + 1) * stop.every
        self.next_checkpoint = (steps // checkpoint_every + 1) * checkpoint_every
        self.stopped = bool(curve) and stop.reached(curve[-1][stop.metric])
        self.bar: Callable[[int, float | None], None] = lambda n, s: None

    def before_step(self, vec: Any) -> None:
        if self.recorder.in_episode:
            return
        steps = self.model.num_timesteps
        if steps >= self.next_checkpoint:
            self.chunks = self.checkpoints.save(self.model, self.recorder,
                                                self.env.state_before_reset, self.curve,
                                                self.chunks, self.model._last_obs)
            self.next_checkpoint = (steps // self.checkpoint_every + 1) * self.checkpoint_every
        self.recorder.begin(self.model._last_obs[0], vec.reset_infos[0])

    def after_step(self, local: dict) -> bool:
        info = local["infos"][0]
        done = bool(local["dones"][0])
        truncated = bool(info.get("TimeLimit.truncated", False))
        next_obs = info["terminal_observation"] if done else local["new_obs"][0]
        self.recorder.step(local["actions"][0], local["rewards"][0], next_obs,
                           done and not truncated, truncated, info)
        steps = self.model.num_timesteps
        if not done:
            return True
        self.recorder.end()
        if steps >= self.next_eval:
            success, ret = evaluate_policy(self.model, self.make_env, self.stop.episodes)
            self.curve.append({"steps": steps, "success": success, "return": ret})
            self.next_eval = (steps // self.stop.every + 1) * self.stop.every
            self.stopped = self.stop.reached(self.curve[-1][self.stop.metric])
        self.bar(steps, self.curve[-1]["success"] if self.curve else None)
        return not self.stopped


@contextlib.contextmanager
def _progress(label: str, total: int, enabled: bool) -> Iterator[Callable[[int, float | None], None]]:
    if not enabled:
        yield lambda n, s: None
        return
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
               TextColumn("success {task.fields[success]}"), TimeRemainingColumn())
    with Progress(*columns, console=Console(stderr=True)) as bar:
        task = bar.add_task(label, total=total, success="-")

        def update(n: int, success: float | None) -> None:
            bar.update(task, completed=n, success="-" if success is None else f"{success:.0%}")

        yield update


def rollout_policy(model: Any, make_env: Callable[[], Any], record: Callable[[dict], dict],
                   rows: int, seed: int, deterministic: bool = False) -> list[Episode]:
    """``rows`` steps of a learner's policy (sampled actions unless ``deterministic``)."""
    import torch

    torch.manual_seed(seed)
    env = make_env()
    recorder = _Recorder(record)
    steps, episode = 0, 0
    while steps < rows:
        obs, info = env.reset(seed=seed + episode)
        recorder.begin(obs, info)
        done = False
        while not done and steps < rows:
            action, _ = model.predict(obs, deterministic=deterministic)
            obs, reward, terminated, truncated, info = env.step(action)
            steps += 1
            truncated = truncated or steps == rows
            recorder.step(action, reward, obs, terminated, truncated, info)
            done = terminated or truncated
        recorder.end()
        episode += 1
    env.close()
    return recorder.done
