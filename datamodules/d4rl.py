"""State-sequence windows from offline-RL datasets for return-conditioned planning (Decision Diffuser).

The data is a D4RL HDF5 file (``observations`` (N, obs_dim), ``actions`` (N, act_dim), ``rewards`` (N,),
``terminals`` (N,), ``timeouts`` (N,)) or a local Minari dataset (``path="minari:<dataset id>"``). Its
transitions are cut into episodes at ``terminals | timeouts``; a trailing run with neither flag was cut by the
end of the file and is kept as an episode that is not terminal (and not complete).

Windowing follows Decision Diffuser (Ajay et al. 2022), whose replay buffer the Guided Flows RL code uses:

* an episode ``e`` of length ``L`` gets the termination penalty added to ``r_{L-1}`` when it ends in a true
  terminal (not a timeout), and is padded with ``H - 1`` raw zeros (states, actions, rewards), so that every
  start ``t in 0..L-1`` gives a window ``s_t .. s_{t+H-1}`` (``use_padding=True``); steps past ``L - 1`` are
  padding, with ``mask`` False;
* states are normalized ``(s - mu) / max(sigma, eps)``, with ``mu, sigma`` the per-dimension mean and
  (population) std over the valid steps of the *training* episodes; the padding zeros are normalized with the
  same statistics (as Diffuser normalizes its whole zero-padded buffer), so a padded step reads ``-mu / sigma``;
* the condition is the discounted return ``R_t = sum_{k>=0} gamma^k r_{t+k}`` to the episode end
  (``returns="to_go"``, Decision Diffuser) or over the window only, ``sum_{k=0}^{H-1} gamma^k r_{t+k}``
  (``returns="window"``, the paper's Section 5.1), divided by ``reward_scale``.

Batches are dicts ``{"x": (B, H, obs_dim), "cond": (B, 1), "actions": (B, H, act_dim), "mask": (B, H) bool}``;
``x`` and ``cond`` are what :class:`gf.module.GuidedFlowModule` reads, the rest feeds an inverse-dynamics model.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from lightning.pytorch import LightningDataModule
from torch import Tensor
from torch.utils.data import DataLoader, Dataset

from datamodules.loaders import train_loader

D4RL_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts")

#: D4RL's reference returns ``(random, expert)`` per env family (``d4rl.infos.REF_MIN_SCORE / REF_MAX_SCORE``).
D4RL_REF_SCORES: dict[str, tuple[float, float]] = {
    "hopper": (-20.272305, 3234.3),
    "walker2d": (1.629008, 4592.3),
    "halfcheetah": (-280.178953, 12135.0),
}

#: Decision Diffuser's ``returns_scale`` per env family: the condition is ``R / reward_scale``.
DEFAULT_REWARD_SCALES: dict[str, float] = {"hopper": 400.0, "walker2d": 550.0, "halfcheetah": 1200.0}

#: The env id inferred from a family name found in a file name.
DEFAULT_ENV_IDS: dict[str, str] = {"hopper": "Hopper-v5", "walker2d": "Walker2d-v5", "halfcheetah": "HalfCheetah-v5"}

MINARI_PREFIX = "minari:"


def env_family(env_id: str) -> str:
    """The env id lower-cased with everything from ``"-v"`` removed: ``"Hopper-v5" -> "hopper"``."""
    s = str(env_id).lower()
    i = s.find("-v")
    return s if i < 0 else s[:i]


def normalized_score(env_id: str, raw: Any, ref_scores: tuple[float, float] | None = None) -> Any:
    """The normalized score as a fraction, ``(raw - ref_min) / (ref_max - ref_min)`` (the paper's tables: 0.84 is
    D4RL's 84; D4RL's ``get_normalized_score`` returns the fraction too).

    ``ref_scores = (ref_min, ref_max)`` overrides :data:`D4RL_REF_SCORES` (looked up by :func:`env_family`);
    an env with neither gives NaN. ``raw`` may be a number (a float comes back) or an array (an array comes back).
    """
    if ref_scores is None:
        ref_scores = D4RL_REF_SCORES.get(env_family(env_id))
    scalar = np.ndim(raw) == 0
    if ref_scores is None:
        out = np.full(np.shape(raw), math.nan)
    else:
        lo, hi = float(ref_scores[0]), float(ref_scores[1])
        if hi == lo:
            raise ValueError(f"ref_scores for {env_id!r} have min == max == {lo}")
        out = (np.asarray(raw, dtype=np.float64) - lo) / (hi - lo)
    return float(out) if scalar else out


def infer_env_id(name: str) -> str | None:
    """The default env id of the first family name (halfcheetah, walker2d, hopper) found in ``name``, else None."""
    s = os.path.basename(str(name).rstrip("/")).lower().replace("_", "").replace("-", "")
    s_full = str(name).lower().replace("_", "").replace("-", "")
    for fam in ("halfcheetah", "walker2d", "hopper"):  # halfcheetah first: no family name is inside another
        if fam in s or fam in s_full:
            return DEFAULT_ENV_IDS[fam]
    return None


@dataclass
class Trajectories:
    """Transitions cut into episodes; ``rewards`` are raw (no termination penalty).

    Episode ``e`` covers rows ``offsets[e] : offsets[e] + lengths[e]``; ``terminal[e]`` when it ends in a true
    terminal, ``timeout[e]`` when it ends in a timeout only, neither when the data ended mid-episode.
    """

    observations: np.ndarray  # (N, obs_dim) float32
    actions: np.ndarray  # (N, act_dim) float32
    rewards: np.ndarray  # (N,) float64
    lengths: np.ndarray  # (E,) int64
    terminal: np.ndarray  # (E,) bool
    timeout: np.ndarray  # (E,) bool
    source: str
    attrs: dict[str, Any] = field(default_factory=dict)
    minari_ref_scores: tuple[float, float] | None = None

    @property
    def offsets(self) -> np.ndarray:
        return np.concatenate([[0], np.cumsum(self.lengths)[:-1]]).astype(np.int64)

    @property
    def complete(self) -> np.ndarray:
        """Episodes that end in a terminal or a timeout (not cut by the end of the data)."""
        return self.terminal | self.timeout

    def episode_returns(self) -> np.ndarray:
        """Undiscounted raw return of every episode: ``(E,)`` float64."""
        return np.add.reduceat(self.rewards, self.offsets) if len(self.lengths) else np.zeros(0)


def split_episodes(terminals: np.ndarray, timeouts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(lengths, terminal, timeout)`` of the episodes in a flat stream: a step with either flag ends its episode.

    A step with both flags counts as a terminal (the env really terminated); a trailing run with neither flag is
    an episode too, with both flags False.
    """
    terminals, timeouts = np.asarray(terminals, dtype=bool), np.asarray(timeouts, dtype=bool)
    n = terminals.shape[0]
    ends = np.flatnonzero(terminals | timeouts)
    if n and (len(ends) == 0 or ends[-1] != n - 1):
        ends = np.append(ends, n - 1)
        cut_last = True
    else:
        cut_last = False
    lengths = np.diff(np.concatenate([[-1], ends])).astype(np.int64)
    terminal, timeout = terminals[ends].copy(), timeouts[ends] & ~terminals[ends]
    if cut_last:
        terminal[-1] = timeout[-1] = False
    return lengths, terminal, timeout


def _plain(v: Any) -> Any:
    """An HDF5 attr as a plain Python value (bytes decoded, numpy scalars and arrays unwrapped)."""
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    if isinstance(v, np.ndarray):
        return [_plain(x) for x in v.tolist()] if v.ndim else _plain(v.item())
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v


def _check_finite(name: str, key: str, a: np.ndarray) -> None:
    if a.dtype.kind in "fc":
        bad = ~np.isfinite(a)
        if bad.any():
            row = int(np.argwhere(bad)[0][0])
            raise ValueError(f"{name}: dataset {key!r} has a non-finite value (NaN or inf) at row {row}")


def _as_2d(name: str, key: str, a: np.ndarray) -> np.ndarray:
    if a.ndim == 1:
        return a[:, None]
    if a.ndim != 2:
        raise ValueError(f"{name}: dataset {key!r} must be 2-D (N, dim), got shape {a.shape}")
    return a


def _as_1d(name: str, key: str, a: np.ndarray) -> np.ndarray:
    if a.ndim == 2 and a.shape[1] == 1:
        return a[:, 0]
    if a.ndim != 1:
        raise ValueError(f"{name}: dataset {key!r} must be 1-D (N,), got shape {a.shape}")
    return a


def _validate(name: str, arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Shapes, equal lengths and finiteness of the five D4RL arrays; errors name ``name`` and the key."""
    out = {k: (_as_2d if k in ("observations", "actions") else _as_1d)(name, k, np.asarray(arrays[k]))
           for k in D4RL_KEYS}
    n = out["observations"].shape[0]
    for k in D4RL_KEYS[1:]:
        if out[k].shape[0] != n:
            raise ValueError(f"{name}: dataset {k!r} has {out[k].shape[0]} rows but 'observations' has {n}")
    if n == 0:
        raise ValueError(f"{name}: empty dataset (0 transitions)")
    for k in D4RL_KEYS:
        _check_finite(name, k, out[k])
    return out


def _trajectories(name: str, arrays: dict[str, np.ndarray],
                  episodes: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None, **kw: Any) -> Trajectories:
    """Validated arrays cut into episodes (``episodes = (lengths, terminal, timeout)`` when already known)."""
    a = _validate(name, arrays)
    lengths, terminal, timeout = episodes if episodes is not None else split_episodes(a["terminals"], a["timeouts"])
    return Trajectories(observations=a["observations"].astype(np.float32), actions=a["actions"].astype(np.float32),
                        rewards=a["rewards"].astype(np.float64), lengths=lengths, terminal=terminal,
                        timeout=timeout, source=name, **kw)


def missing_dataset_message(path: str) -> str:
    """One line for a D4RL file that is not there: the command that makes one here, and where real data come from."""
    import re

    name = os.path.basename(path)
    m = re.match(r"(hopper|walker2d|halfcheetah)-(medium-replay|medium-expert|medium|expert)-s(\d+)\.hdf5$", name)
    env = {"hopper": "Hopper-v5", "walker2d": "Walker2d-v5", "halfcheetah": "HalfCheetah-v5"}
    make = (f"python tools/make_d4rl_dataset.py --env {env[m.group(1)]} --kind {m.group(2)} --seed {m.group(3)} "
            f"--transitions 200000 --out {path}" if m else
            f"python tools/make_d4rl_dataset.py --env Hopper-v5 --kind medium --seed 0 --out {path}")
    minari = f"; for a Minari dataset write path='{MINARI_PREFIX}{path}'" if "/" in path and "." not in path else ""
    return (f"{path}: no such file. Make one here with `{make}` (a PPO behaviour policy in gymnasium MuJoCo, about 5 "
            "minutes on 2 cores), or give a real D4RL file (hopper-medium-v2.hdf5 etc., from the D4RL datasets) or a "
            "Minari dataset id (path='minari:mujoco/hopper/medium-v0', pip install -e '.[minari]') with "
            f"--data.init_args.path{minari}")


def read_d4rl_hdf5(path: str) -> Trajectories:
    """Read a D4RL-layout HDF5 file (``next_observations`` and ``infos/*`` are ignored, except the optional
    ``infos/cut`` of ``tools/make_d4rl_dataset.py``: an episode whose last step it flags is not complete), with
    its file attrs."""
    import h5py

    if not os.path.exists(path):
        raise FileNotFoundError(missing_dataset_message(path))
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise OSError(f"{path}: not an HDF5 file ({e})") from e
    with f:
        for k in D4RL_KEYS:
            if k not in f or not isinstance(f[k], h5py.Dataset):
                raise KeyError(f"{path}: missing dataset {k!r} (a D4RL file needs {', '.join(D4RL_KEYS)})")
        arrays = {k: f[k][()] for k in D4RL_KEYS}
        attrs = {k: _plain(v) for k, v in f.attrs.items()}
        cut = f["infos/cut"][()] if "infos/cut" in f else None
    traj = _trajectories(path, arrays, attrs=attrs)
    if cut is not None and len(cut) == len(traj.rewards):
        # tools/make_d4rl_dataset.py flags an episode the transition budget cut short: it ends in a timeout (so
        # readers see its end) but it is not a complete episode for the dataset's average return
        ends = traj.offsets + traj.lengths - 1
        traj.timeout = traj.timeout & ~np.asarray(cut, dtype=bool)[ends]
    return traj


def read_minari(dataset_id: str) -> Trajectories:
    """Read a local Minari dataset (``MINARI_DATASETS_PATH``, no download) as transitions cut into episodes.

    An episode's ``observations`` has ``T + 1`` rows (the last is the final next state and is dropped); its
    ``terminations`` / ``truncations`` become the D4RL ``terminals`` / ``timeouts``. ``ref_min_score`` and
    ``ref_max_score`` in ``dataset.storage.metadata`` are kept as ``minari_ref_scores``.
    """
    try:
        import minari
    except ImportError as e:
        raise ImportError(f"reading {MINARI_PREFIX}{dataset_id} needs the minari package: pip install minari") from e
    name = MINARI_PREFIX + dataset_id
    dataset = minari.load_dataset(dataset_id)
    cols: dict[str, list[np.ndarray]] = {k: [] for k in D4RL_KEYS}
    for i, ep in enumerate(dataset.iterate_episodes()):
        eid = getattr(ep, "id", i)
        obs = ep.observations
        if isinstance(obs, dict):
            raise ValueError(f"{name}: episode {eid} has dict observations (keys {sorted(obs)}); "
                             "only flat array observations are supported")
        obs, act = np.asarray(obs), np.asarray(ep.actions)
        t = act.shape[0]
        if obs.shape[0] != t + 1:
            raise ValueError(f"{name}: episode {eid} has {obs.shape[0]} 'observations' but {t} 'actions' "
                             "(Minari episodes have T + 1 observations)")
        if t == 0:
            continue
        for k, v in (("observations", obs[:t]), ("actions", act), ("rewards", ep.rewards),
                     ("terminals", ep.terminations), ("timeouts", ep.truncations)):
            v = np.asarray(v)
            if v.shape[0] != t:
                raise ValueError(f"{name}: episode {eid} has {v.shape[0]} rows of {k!r} but {t} 'actions'")
            cols[k].append(v)
    if not cols["actions"]:
        raise ValueError(f"{name}: empty dataset (0 transitions)")
    # Minari's episodes are explicit: each ends where it ends, with the flags of its last step
    lengths = np.array([len(a) for a in cols["actions"]], dtype=np.int64)
    last_term = np.array([bool(np.asarray(v, dtype=bool)[-1]) for v in cols["terminals"]])
    last_trunc = np.array([bool(np.asarray(v, dtype=bool)[-1]) for v in cols["timeouts"]])
    episodes = (lengths, last_term, last_trunc & ~last_term)
    arrays = {k: np.concatenate(v) for k, v in cols.items()}
    metadata = dict(getattr(getattr(dataset, "storage", None), "metadata", None) or {})
    ref = None
    if metadata.get("ref_min_score") is not None and metadata.get("ref_max_score") is not None:
        ref = (float(metadata["ref_min_score"]), float(metadata["ref_max_score"]))
    attrs: dict[str, Any] = {}
    spec = metadata.get("env_spec")
    if isinstance(spec, str):
        try:
            spec = json.loads(spec)
        except ValueError:
            spec = None
    if isinstance(spec, dict) and isinstance(spec.get("id"), str):
        attrs["env_id"] = spec["id"]
    return _trajectories(name, arrays, episodes=episodes, attrs=attrs, minari_ref_scores=ref)


def ranges(offsets: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """``concat(offsets[e] + arange(lengths[e]) for e)`` without a Python loop."""
    offsets, lengths = np.asarray(offsets, np.int64), np.asarray(lengths, np.int64)
    n = int(lengths.sum())
    base = np.repeat(np.cumsum(lengths) - lengths, lengths)
    return np.repeat(offsets, lengths) + (np.arange(n, dtype=np.int64) - base)


def discounted_returns(rewards: np.ndarray, offsets: np.ndarray, lengths: np.ndarray, pad: int,
                       discount: float, horizon: int | None = None) -> np.ndarray:
    """Per valid step of a padded buffer: ``sum_{k>=0} gamma^k r_{t+k}`` to the episode end, or with
    ``horizon=H`` only ``sum_{k=0}^{H-1} gamma^k r_{t+k}``.

    ``rewards`` is the padded buffer (episode ``e`` at ``offsets[e] : offsets[e] + lengths[e]``, followed by
    ``pad >= 1`` zeros); the result has the buffer's shape and is 0 at padding.
    """
    out = np.zeros_like(rewards, dtype=np.float64)
    if horizon is None:  # backwards over time, vectorized over episodes: R_t = r_t + gamma R_{t+1}
        for t in range(int(lengths.max()) - 1, -1, -1):
            idx = offsets[lengths > t] + t
            out[idx] = rewards[idx] + discount * out[idx + 1]
        return out
    if horizon - 1 > pad:
        raise ValueError(f"a window of {horizon} steps needs >= {horizon - 1} padding steps, got {pad}")
    valid = ranges(offsets, lengths)
    acc = np.zeros(valid.shape[0])
    for k in range(horizon):
        acc += discount**k * rewards[valid + k]
    out[valid] = acc
    return out


class WindowDataset(Dataset):
    """Windows ``buffer[s : s + H]`` of a padded buffer shared by the splits, one per start ``s`` in ``starts``.

    Items are dicts ``{"x": (H, obs_dim), "cond": (1,), "actions": (H, act_dim), "mask": (H,) bool}``;
    ``episodes[i]`` and ``steps[i]`` say which episode and in-episode start window ``i`` is.
    """

    def __init__(self, states: Tensor, actions: Tensor, mask: Tensor, starts: Tensor, cond: Tensor,
                 horizon: int, episodes: Tensor | None = None, steps: Tensor | None = None) -> None:
        if cond.shape != (starts.shape[0], 1):
            raise ValueError(f"cond must have shape ({starts.shape[0]}, 1), got {tuple(cond.shape)}")
        if starts.numel() and int(starts.max()) + horizon > states.shape[0]:
            raise ValueError("a window runs past the end of the padded buffer")
        self.states, self.actions, self.mask, self.starts, self.cond = states, actions, mask, starts, cond
        self.horizon, self.episodes, self.steps = horizon, episodes, steps

    def __len__(self) -> int:
        return self.starts.shape[0]

    def __getitem__(self, i: int) -> dict[str, Tensor]:
        s = int(self.starts[i])
        sl = slice(s, s + self.horizon)
        return {"x": self.states[sl], "cond": self.cond[i], "actions": self.actions[sl], "mask": self.mask[sl]}


_META_ATTRS = ("obs_dim", "act_dim", "env_id", "reward_scale", "horizon", "discount", "returns",
               "dataset_return", "dataset_normalized_return")


class D4RLDataModule(LightningDataModule):
    """Return-conditioned state windows from a D4RL HDF5 file or a Minari dataset (see the module docstring).

    ``path``: an HDF5 file, or ``"minari:<id>"`` (e.g. ``"minari:mujoco/hopper/medium-v0"``, needs ``minari``).
    ``env_id``: else the file attr ``env_id``, else a family name in the file name (``hopper`` -> ``Hopper-v5``).
    ``reward_scale``: else Decision Diffuser's default for the family (hopper 400, walker2d 550, halfcheetah 1200).
    ``val_fraction`` of the *episodes* (``round``, at least one when > 0, never all) go to validation, chosen by a
    permutation seeded with ``seed``; with a single episode everything trains, with a warning, and the
    validation loader is empty.

    After :meth:`setup`: ``obs_dim``, ``act_dim``, ``env_id``, ``reward_scale``, ``state_mean`` / ``state_std``
    (float32 ``(obs_dim,)``), ``dataset_return`` (mean undiscounted raw return of the complete episodes, i.e.
    those that end in a terminal or a timeout, over the whole file; of all episodes if none is complete),
    ``dataset_normalized_return`` (a fraction, D4RL's reference scores; NaN for unknown envs), ``minari_ref_scores`` and
    :meth:`metadata`, which is also the ``state_dict`` Lightning stores in checkpoints.
    """

    def __init__(
        self,
        path: str,
        horizon: int = 64,
        batch_size: int = 64,
        env_id: str | None = None,
        reward_scale: float | None = None,
        discount: float = 0.99,
        termination_penalty: float = -100.0,
        max_path_length: int = 1000,
        returns: str = "to_go",
        val_fraction: float = 0.1,
        seed: int = 0,
        num_workers: int = 0,
    ) -> None:
        super().__init__()
        self.save_hyperparameters()
        if horizon < 2:
            raise ValueError(f"horizon must be >= 2, got {horizon}")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if not 0.0 <= val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
        if not 0.0 < discount <= 1.0:
            raise ValueError(f"discount must be in (0, 1], got {discount}")
        if returns not in ("to_go", "window"):
            raise ValueError(f"returns must be 'to_go' or 'window', got {returns!r}")
        if max_path_length < 1:
            raise ValueError(f"max_path_length must be >= 1, got {max_path_length}")
        if reward_scale is not None and not reward_scale > 0:
            raise ValueError(f"reward_scale must be > 0, got {reward_scale}")
        if num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {num_workers}")
        self.path, self.horizon, self.batch_size = str(path), int(horizon), int(batch_size)
        self.discount, self.termination_penalty = float(discount), float(termination_penalty)
        self.max_path_length, self.returns, self.val_fraction = int(max_path_length), returns, float(val_fraction)
        self.seed, self.num_workers = int(seed), int(num_workers)
        self._env_id_arg, self._reward_scale_arg = env_id, reward_scale
        self.env_id: str | None = env_id
        self.reward_scale: float | None = None if reward_scale is None else float(reward_scale)
        self.obs_dim: int | None = None
        self.act_dim: int | None = None
        self.state_mean: Tensor | None = None
        self.state_std: Tensor | None = None
        self.dataset_return: float | None = None
        self.dataset_normalized_return: float | None = None
        self.minari_ref_scores: tuple[float, float] | None = None
        self._meta: dict[str, Any] | None = None
        self._loaded = False

    # ---------------------------------------------------------------- reading
    def read(self) -> Trajectories:
        """The trajectories at ``path`` (an HDF5 file or ``minari:<id>``)."""
        if self.path.startswith(MINARI_PREFIX):
            return read_minari(self.path[len(MINARI_PREFIX):])
        return read_d4rl_hdf5(os.path.expanduser(self.path))

    def _resolve_env_id(self, traj: Trajectories) -> str:
        if self._env_id_arg:
            return str(self._env_id_arg)
        if traj.attrs.get("env_id"):
            return str(traj.attrs["env_id"])
        inferred = infer_env_id(self.path[len(MINARI_PREFIX):] if self.path.startswith(MINARI_PREFIX) else self.path)
        if inferred is None:
            raise ValueError(f"{self.path}: cannot tell the environment (no 'env_id' attr and no hopper / walker2d / "
                             "halfcheetah in the name); give the option env_id (e.g. env_id: Hopper-v5)")
        return inferred

    def _resolve_reward_scale(self, env_id: str) -> float:
        if self._reward_scale_arg is not None:
            return float(self._reward_scale_arg)
        fam = env_family(env_id)
        if fam not in DEFAULT_REWARD_SCALES:
            raise ValueError(f"no default reward_scale for env {env_id!r} (family {fam!r}; defaults exist for "
                             f"{', '.join(DEFAULT_REWARD_SCALES)}); give the option reward_scale")
        return DEFAULT_REWARD_SCALES[fam]

    def split(self, num_episodes: int) -> tuple[np.ndarray, np.ndarray]:
        """Sorted ``(train, val)`` episode indices: ``round(val_fraction E)`` (>= 1 when > 0, <= E - 1) held out."""
        n_val = 0
        if self.val_fraction > 0 and num_episodes >= 2:
            n_val = min(max(1, round(self.val_fraction * num_episodes)), num_episodes - 1)
        elif self.val_fraction > 0:
            warnings.warn(f"{self.path}: a single episode, so nothing is held out for validation "
                          f"(val_fraction={self.val_fraction} ignored); the validation loader is empty", stacklevel=3)
        perm = torch.randperm(num_episodes, generator=torch.Generator().manual_seed(self.seed)).numpy()
        return np.sort(perm[n_val:]), np.sort(perm[:n_val])

    # ---------------------------------------------------------------- setup
    def setup(self, stage: str | None = None) -> None:
        if self._loaded:
            return
        traj = self.read()
        H, E = self.horizon, len(traj.lengths)
        too_long = np.flatnonzero(traj.lengths > self.max_path_length)
        if too_long.size:
            e = int(too_long[0])
            raise ValueError(f"{traj.source}: episode {e} has {int(traj.lengths[e])} steps, more than "
                             f"max_path_length={self.max_path_length}; raise the option max_path_length")
        env_id = self._resolve_env_id(traj)
        reward_scale = self._resolve_reward_scale(env_id)

        # padded buffer: episode e at pad_off[e] : pad_off[e] + L_e, then H - 1 zeros
        seg = traj.lengths + (H - 1)
        pad_off = np.concatenate([[0], np.cumsum(seg)[:-1]]).astype(np.int64)
        total = int(seg.sum())
        valid = ranges(pad_off, traj.lengths)
        obs_dim, act_dim = traj.observations.shape[1], traj.actions.shape[1]
        states = np.zeros((total, obs_dim), np.float32)
        actions = np.zeros((total, act_dim), np.float32)
        rewards = np.zeros(total, np.float64)
        mask = np.zeros(total, bool)
        states[valid], actions[valid], rewards[valid], mask[valid] = traj.observations, traj.actions, traj.rewards, True
        last = pad_off + traj.lengths - 1
        rewards[last[traj.terminal]] += self.termination_penalty

        train_eps, val_eps = self.split(E)
        train_rows = ranges(traj.offsets[train_eps], traj.lengths[train_eps])
        train_states = traj.observations[train_rows].astype(np.float64)
        mean, std = train_states.mean(0), np.maximum(train_states.std(0), 1e-6)
        states = ((states - mean) / std).astype(np.float32)  # padding zeros too, as Diffuser's buffer

        ret = discounted_returns(rewards, pad_off, traj.lengths, H - 1, self.discount,
                                 horizon=None if self.returns == "to_go" else H)
        cond = (ret / reward_scale).astype(np.float32)

        bufs = tuple(torch.from_numpy(a) for a in (states, actions, mask))

        def windows(eps: np.ndarray) -> WindowDataset:
            ep = np.repeat(eps, traj.lengths[eps]).astype(np.int64)
            step = ranges(np.zeros(len(eps), np.int64), traj.lengths[eps])
            starts = pad_off[ep] + step
            return WindowDataset(*bufs, torch.from_numpy(starts), torch.from_numpy(cond[starts][:, None].copy()), H,
                                 episodes=torch.from_numpy(ep), steps=torch.from_numpy(step))

        self.train_set, self.val_set = windows(train_eps), windows(val_eps)
        self.train_episodes, self.val_episodes = train_eps.tolist(), val_eps.tolist()
        self.trajectories = traj

        ep_returns = traj.episode_returns()
        complete = traj.complete
        self.env_id, self.reward_scale, self.obs_dim, self.act_dim = env_id, reward_scale, obs_dim, act_dim
        self.state_mean = torch.from_numpy(mean.astype(np.float32))
        self.state_std = torch.from_numpy(std.astype(np.float32))
        self.dataset_return = float(ep_returns[complete].mean() if complete.any() else ep_returns.mean())
        self.dataset_normalized_return = normalized_score(env_id, self.dataset_return)
        self.minari_ref_scores = traj.minari_ref_scores
        ref: dict[str, list[float]] = {}
        if env_family(env_id) in D4RL_REF_SCORES:
            ref["d4rl"] = list(D4RL_REF_SCORES[env_family(env_id)])
        if traj.minari_ref_scores is not None:
            ref["minari"] = list(traj.minari_ref_scores)
        self._meta = {
            "source": self.path,
            "num_episodes": E,
            "num_complete_episodes": int(complete.sum()),
            "num_terminal_episodes": int(traj.terminal.sum()),
            "num_train_episodes": len(train_eps),
            "num_val_episodes": len(val_eps),
            "num_transitions": int(traj.lengths.sum()),
            "num_train_windows": len(self.train_set),
            "num_val_windows": len(self.val_set),
            "dataset_return_all_episodes": float(ep_returns.mean()),
            "ref_scores": ref,
            "termination_penalty": self.termination_penalty,
            "max_path_length": self.max_path_length,
            "val_fraction": self.val_fraction,
            "split_seed": self.seed,
            "file_attrs": {k: v for k, v in traj.attrs.items() if isinstance(v, (str, int, float, bool, list))},
        }
        for k in ("kind", "seed"):
            if k in traj.attrs:
                self._meta[k] = traj.attrs[k]
        self._loaded = True

    # ---------------------------------------------------------------- metadata
    def metadata(self) -> dict[str, Any]:
        """Plain-Python description of the data (JSON-serializable): what a checkpoint needs to plan and score."""
        if self._meta is None:
            raise RuntimeError("D4RLDataModule.metadata() needs setup() (or load_state_dict()) first")
        out = {k: getattr(self, k) for k in _META_ATTRS}
        out["state_mean"] = self.state_mean.tolist()
        out["state_std"] = self.state_std.tolist()
        out.update(self._meta)
        return json.loads(json.dumps(out))  # plain types only (and a deep copy)

    def state_dict(self) -> dict[str, Any]:
        return self.metadata() if self._meta is not None else {}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Restore :meth:`metadata` (e.g. from a checkpoint). Before :meth:`setup` it sets the attributes, so a
        planner can be rebuilt without the data; after it, a different ``obs_dim`` / ``act_dim`` / ``horizon``
        is an error and different normalization statistics a warning (the data's own are kept)."""
        if not state_dict:
            return
        meta = dict(state_dict)
        if self._loaded:
            for k in ("obs_dim", "act_dim", "horizon"):
                if k in meta and meta[k] != getattr(self, k):
                    raise ValueError(f"checkpoint data has {k}={meta[k]} but {self.path} gives {getattr(self, k)}")
            for k in ("state_mean", "state_std"):
                if k in meta and not torch.allclose(torch.tensor(meta[k], dtype=torch.float32), getattr(self, k),
                                                    rtol=1e-5, atol=1e-6):
                    warnings.warn(f"the checkpoint's {k} differs from the one fitted on {self.path}; "
                                  "keeping the data's", stacklevel=2)
            return
        for k in _META_ATTRS:
            if k in meta:
                setattr(self, k, meta[k])
        for k in ("state_mean", "state_std"):
            if k in meta:
                setattr(self, k, torch.tensor(meta[k], dtype=torch.float32))
        if "minari" in meta.get("ref_scores", {}):
            self.minari_ref_scores = tuple(meta["ref_scores"]["minari"])
        self._meta = {k: v for k, v in meta.items() if k not in _META_ATTRS and k not in ("state_mean", "state_std")}

    def normalize_states(self, s: Tensor) -> Tensor:
        """``(s - mean) / std`` with the fitted statistics (on ``s``'s device and dtype)."""
        return (s - self.state_mean.to(s)) / self.state_std.to(s)

    def unnormalize_states(self, x: Tensor) -> Tensor:
        """``x std + mean``: the inverse of :meth:`normalize_states`."""
        return x * self.state_std.to(x) + self.state_mean.to(x)

    # ---------------------------------------------------------------- loaders
    def train_dataloader(self) -> DataLoader:
        if len(self.train_set) < self.batch_size:
            raise ValueError(f"{self.path}: {len(self.train_set)} training windows, fewer than batch_size="
                             f"{self.batch_size} (drop_last=True would give no batch); lower the option batch_size")
        # shuffled by seed and resumable mid-epoch
        return train_loader(self.train_set, batch_size=self.batch_size, seed=self.seed, num_workers=self.num_workers)

    def val_dataloader(self) -> DataLoader:
        # one fixed random order (by seed): a limit_val_batches subset then covers windows of every validation
        # episode, the same windows at every validation (the best-IDM choice compares like with like)
        order = torch.randperm(len(self.val_set), generator=torch.Generator().manual_seed(self.seed + 1)).tolist()
        return DataLoader(self.val_set, batch_size=self.batch_size, sampler=order, num_workers=self.num_workers)

    def test_dataloader(self) -> DataLoader:
        return self.val_dataloader()

    def predict_dataloader(self) -> DataLoader:
        return self.val_dataloader()
