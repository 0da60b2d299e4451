"""Offline training of the Decision Transformer (or the behaviour-cloning MLP, `BCConfig`) on a dataset
from `intersect generate`: the same windows, loss and optimiser for both.

A run folder holds `checkpoint/` (weights and optimiser state in safetensors, everything else in
JSON: no pickle, so a checkpoint from someone else cannot run code), `loss.csv` and `loss.png`. A
checkpoint is written at the end of every iteration; rerunning the same command resumes from it, and
with the same seed ends with the same weights as a run that was never interrupted. With
`keep_iterations` every iteration's model is kept too (`iterations/NN/`), and a model chosen among
them may be put in `selected/`: that is then the model of the run.
"""
from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from dt.config import DT_KIND, BCConfig, DTConfig, TrainConfig, copy_model, model_folder, window_steps
from dt.dataset import Dataset
from dt.model import (HUMAN_WEIGHTS, MODEL_KINDS, build_model, kind_of, state_features, use_fused_kernels,
                      with_humans)
from sumo_bridge.errors import ConfigError, SimulationError


def uses_bf16(device: torch.device, precision: str) -> bool:
    """Whether a training step on `device` runs under bf16 autocast with `train.precision`."""
    if precision == "auto":
        cpu_bf16 = bool(getattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)()) or bool(
            getattr(torch.cpu, "_is_amx_tile_supported", lambda: False)())
        precision = "bf16" if device.type == "cuda" or cpu_bf16 else "fp32"
    return precision == "bf16"


def autocast_for(device: torch.device, precision: str):
    """The autocast context of a training step."""
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=uses_bf16(device, precision))


def pick_device(name: str) -> torch.device:
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("train.device is 'cuda' but no CUDA device is available")
    return torch.device("cuda" if name in ("auto", "cuda") and torch.cuda.is_available() else "cpu")


@dataclass
class Normaliser:
    """State feature statistics and the return scale, saved with the model."""

    mean: np.ndarray
    std: np.ndarray
    return_scale: float
    target_return: float
    """Mean return of the training episodes: the default initial return-to-go of a rollout."""

    @classmethod
    def from_dataset(cls, data: Dataset, episodes: int, return_scale: float) -> Normaliser:
        feats, returns = [], []
        for i in range(min(episodes, data.n_episodes)):
            ep = data.episode(i)
            feats.append(features(ep).numpy())
        for shard in data.shards:
            returns.append(np.asarray(shard["episodes"]["return"]))
        returns = [np.concatenate(returns)[data.used]]
        x = np.concatenate(feats)
        std = x.std(axis=0)
        return cls(x.mean(axis=0), np.where(std < 1e-6, 1.0, std), return_scale, float(np.concatenate(returns).mean()))

    def states(self, feats: torch.Tensor) -> torch.Tensor:
        return (feats - torch.as_tensor(self.mean, dtype=feats.dtype, device=feats.device)) / torch.as_tensor(
            self.std, dtype=feats.dtype, device=feats.device)

    def to_json(self) -> dict:
        return {"mean": self.mean.tolist(), "std": self.std.tolist(), "return_scale": self.return_scale,
                "target_return": self.target_return}

    @classmethod
    def from_json(cls, d: dict) -> Normaliser:
        return cls(np.asarray(d["mean"]), np.asarray(d["std"]), d["return_scale"], d["target_return"])


def features(arrays: dict) -> torch.Tensor:
    """Model input features (before normalisation) of dataset arrays: states, status, route_pos."""
    return state_features(torch.from_numpy(arrays["states"]), torch.from_numpy(arrays["status"]),
                          torch.from_numpy(arrays["route_pos"]))


def batch_tensors(batch: dict, norm: Normaliser, device: torch.device,
                  change_weight: float = 1.0) -> tuple[torch.Tensor, ...]:
    """Model inputs and the loss weights of a batch of windows: 0 for padding, for slots not driving and
    for human drivers (their recorded command moved nothing), `change_weight` where the action changes
    from the step before (within the window), else 1."""
    states = to_device(with_humans(norm.states(features(batch)), torch.from_numpy(batch["humans"])), device)
    returns = to_device(torch.from_numpy(batch["rtg"]).unsqueeze(-1), device) / norm.return_scale
    actions = to_device(torch.from_numpy(batch["actions"]), device)
    timesteps = to_device(torch.from_numpy(batch["timesteps"]).long(), device)
    driving = torch.from_numpy((batch["status"] == 1) & (batch["humans"] == 0)).to(torch.float32)
    mask = driving * torch.from_numpy(batch["mask"]).unsqueeze(-1)
    if change_weight != 1.0:
        changed = torch.zeros_like(mask, dtype=torch.bool)
        changed[:, 1:] = (actions[:, 1:] - actions[:, :-1]).abs().cpu() > 0.3
        mask = mask * torch.where(changed, change_weight, 1.0)
    return returns, states, actions, timesteps, to_device(mask, device)


def to_device(t: torch.Tensor, device: torch.device) -> torch.Tensor:
    """A batch tensor on `device`: on CUDA copied from pinned memory while the host goes on."""
    if device.type == "cuda":
        return t.pin_memory().to(device, non_blocking=True)
    return t.to(device)


def for_training(model: torch.nn.Module, device: torch.device) -> torch.nn.Module:
    """The model on `device`; on CUDA with torch's own dropout kernels and fused attention
    (`dt.model.use_fused_kernels`), on a CPU with `keep_mask`'s cheaper masks."""
    return use_fused_kernels(model.to(device), device.type == "cuda")


class StepClock:
    """Says once, at the start of training, the measured time of a step: the mean of the `timed`
    steps after the first (which pays for allocations and kernel choices)."""

    def __init__(self, device: torch.device, precision: str, say=None, timed: int = 5) -> None:
        self.device, self.precision, self.say, self.timed = device, precision, say, timed
        self.steps, self.start = 0, 0.0

    def tick(self) -> None:
        """After each step (its loss read back, so the device has finished it)."""
        self.steps += 1
        if self.steps == 1:
            self.start = time.perf_counter()
        elif self.steps == self.timed + 1 and self.say is not None:
            per_step = (time.perf_counter() - self.start) / self.timed
            kind = "bf16" if uses_bf16(self.device, self.precision) else "fp32"
            self.say(f"train: {per_step:.3f} s per step on {self.device.type} ({kind}), measured over "
                     f"{self.timed} steps")


def chunks(x: torch.Tensor, h: int) -> torch.Tensor:
    """(B, n + h - 1, S) per-step values -> (B, n, h, S): at step t those of steps t .. t+h-1."""
    return x.unfold(1, h, 1).transpose(-1, -2)


def masked_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean squared error weighted by `mask`: 0 for padding and for slots not driving (the simulation
    ignores their actions, so the model is not asked for them)."""
    err = (pred - target) ** 2
    return (err * mask).sum() / mask.sum().clamp(min=1.0)


# ---- checkpoints ---------------------------------------------------------------------------------------
def _optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    state = opt.state_dict()
    tensors, meta = {}, {"param_groups": state["param_groups"], "scalars": {}}
    for pid, st in state["state"].items():
        for key, value in st.items():
            if torch.is_tensor(value):
                tensors[f"{pid}.{key}"] = value.detach().cpu().contiguous()
            else:
                meta["scalars"][f"{pid}.{key}"] = value
    return tensors, meta


def _load_optimizer(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], meta: dict) -> None:
    state: dict[int, dict] = {}
    for name, value in tensors.items():
        pid, key = name.split(".", 1)
        state.setdefault(int(pid), {})[key] = value
    for name, value in meta["scalars"].items():
        pid, key = name.split(".", 1)
        state.setdefault(int(pid), {})[key] = value
    groups = meta["param_groups"]
    for saved, now in zip(groups, opt.state_dict()["param_groups"]):  # a checkpoint from before the human
        saved["params"] = saved["params"] + now["params"][len(saved["params"]):]  # weights: they come last
    opt.load_state_dict({"state": state, "param_groups": groups})


def save_checkpoint(folder: Path, model: torch.nn.Module, opt: torch.optim.Optimizer, sched, info: dict,
                    rng: np.random.Generator, losses: list[tuple[int, int, float, float]]) -> None:
    """Write the checkpoint (with the losses so far) to a temporary folder, then swap it in."""
    tmp, old = folder.with_name(folder.name + ".tmp"), folder.with_name(folder.name + ".old")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    save_file({k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}, tmp / "model.safetensors")
    tensors, meta = _optimizer_tensors(opt)
    tensors["torch_rng"] = torch.get_rng_state()
    save_file(tensors, tmp / "optimizer.safetensors")
    meta.update(scheduler=sched.state_dict(), numpy_rng=rng.bit_generator.state)
    (tmp / "training.json").write_text(json.dumps(meta, indent=1, default=_jsonable))
    (tmp / "model.json").write_text(json.dumps(info, indent=1, sort_keys=True))
    write_losses(tmp, losses)
    if folder.exists():
        shutil.rmtree(old, ignore_errors=True)
        os.replace(folder, old)
    os.replace(tmp, folder)
    shutil.rmtree(old, ignore_errors=True)


def _jsonable(value):
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        return float(value)
    raise TypeError(f"cannot store {type(value).__name__} in a checkpoint")


def load_model(path: Path | str, device: str | torch.device = "cpu") -> tuple[torch.nn.Module, Normaliser, dict]:
    """A trained model (eval mode; its info's `kind` says which, 'dt' when absent), its normaliser and
    its info, from a run (`model_folder`) or a model folder."""
    path = Path(path)
    folder = model_folder(path)
    info_file = folder / "model.json"
    if not info_file.is_file():
        raise ConfigError(f"no trained model at {path} (model.json missing)")
    try:
        info = json.loads(info_file.read_text())
        model = build_model(MODEL_KINDS[info.get("kind", DT_KIND)][0](**info["model"]))
        load_weights(model, load_file(folder / "model.safetensors"))
        norm = Normaliser.from_json(info["normaliser"])
    except (OSError, ValueError, KeyError, TypeError, AttributeError, RuntimeError, ConfigError,
            SafetensorError) as exc:
        raise SimulationError(f"model at {folder} cannot be loaded: {_first_line(exc)}") from exc
    return model.to(device).eval(), norm, info


def load_weights(model: torch.nn.Module, weights: dict[str, torch.Tensor]) -> None:
    """Load saved weights strictly, except that a model saved before the human flags keeps their zeros
    (`dt.model.HumanFlags`)."""
    missing, unexpected = model.load_state_dict(weights, strict=False)
    missing = [k for k in missing if k not in HUMAN_WEIGHTS]
    if missing or unexpected:
        raise RuntimeError(f"weights do not fit the model: missing {missing}, unexpected {unexpected}")


def _first_line(exc: BaseException) -> str:
    """An exception as one short line (a state-dict mismatch is pages long; a KeyError only the key)."""
    if isinstance(exc, KeyError):
        return f"{exc.args[0]!r} missing"
    text = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
    return text if len(text) <= 200 else text[:197] + "..."


# ---- the loop --------------------------------------------------------------------------------------------
def train(model_cfg: DTConfig | BCConfig, cfg: TrainConfig, data_dir: Path, out: Path, resolved_config: dict,
          progress: bool = True, collision_episodes: int | None = None, keep_iterations: bool = False) -> dict:
    """Train (or resume training) into `out`; returns the final model info. `collision_episodes`
    limits the collision episodes used (all when None); `keep_iterations` keeps every iteration's
    model in `out/iterations/NN/`."""
    data = Dataset(data_dir, collision_episodes=collision_episodes)
    resolved_config = {**resolved_config, "collision_episodes_used": collision_episodes}
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    device = pick_device(cfg.device)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    model = for_training(build_model(model_cfg), device)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.learning_rate, weight_decay=cfg.weight_decay)
    # linear warm-up, then constant: `_check_longer` relies on a schedule that does not know the total
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1.0, (s + 1) / max(1, cfg.warmup_steps)))
    out.mkdir(parents=True, exist_ok=True)
    ck = out / "checkpoint"
    losses: list[tuple[int, int, float, float]] = []
    start_iteration = 0
    if (ck / "model.json").is_file():
        try:
            start_iteration, losses, norm = _resume(ck, out, model, opt, sched, rng, resolved_config, data)
        except (OSError, ValueError, KeyError, TypeError, RuntimeError, SafetensorError) as exc:
            raise ConfigError(f"the checkpoint in {ck} is damaged ({_first_line(exc)}); remove {out} or choose "
                              f"another --out") from exc
        last = out / "iterations" / f"{start_iteration:02d}"
        if keep_iterations and not (last / "model.json").is_file():  # stopped between checkpoint and copy
            copy_model(ck, last)
        if start_iteration >= cfg.iterations:
            return json.loads((ck / "model.json").read_text())
        shutil.rmtree(out / "selected", ignore_errors=True)  # chosen among fewer iterations than there will be
    else:
        norm = Normaliser.from_dataset(data, cfg.normalisation_episodes, cfg.return_scale)
    info = {"kind": kind_of(model_cfg), "model": asdict(model_cfg), "normaliser": norm.to_json(),
            "config": resolved_config, "dataset": str(data_dir),
            "dataset_checksums": [s["checksum"] for s in data.manifest["shards"]]}
    autocast = autocast_for(device, cfg.precision)
    steps = window_steps(model_cfg, cfg)
    total = cfg.iterations * cfg.steps_per_iteration
    bar = tqdm(total=total, initial=start_iteration * cfg.steps_per_iteration, unit="step",
               disable=None if progress else True, desc="train")
    clock = StepClock(device, cfg.precision, (lambda text: print(text, flush=True)) if progress else None)
    model.train()
    for iteration in range(start_iteration, cfg.iterations):
        for _ in range(cfg.steps_per_iteration):
            loss = train_step(model, opt, data.windows(steps, cfg.batch_size, rng), norm, device, cfg, autocast)
            clock.tick()
            sched.step()
            losses.append((len(losses) + 1, iteration, loss, float(sched.get_last_lr()[0])))
            bar.update(1)
            bar.set_postfix(loss=f"{loss:.4f}")
        info["iterations_done"] = iteration + 1
        save_checkpoint(ck, model, opt, sched, info, rng, losses)
        if keep_iterations:
            copy_model(ck, out / "iterations" / f"{iteration + 1:02d}")
        write_losses(out, losses)
        if progress and bar.disable:  # no terminal for the bar: a line per iteration instead
            recent = np.mean([row[2] for row in losses[-cfg.steps_per_iteration:]])
            print(f"train: iteration {iteration + 1}/{cfg.iterations}, mean loss {recent:.4f}", flush=True)
    bar.close()
    plot_losses(out, losses)
    return info


def train_step(model: torch.nn.Module, opt: torch.optim.Optimizer, batch: dict, norm: Normaliser,
               device: torch.device, cfg: TrainConfig, autocast) -> float:
    """One optimiser step on a batch of windows; returns its loss."""
    returns, states, actions, timesteps, mask = batch_tensors(batch, norm, device, cfg.change_weight)
    h = model.cfg.action_horizon
    n = actions.shape[1] - h + 1  # the last h-1 steps of a window are only targets of the chunks before them
    with autocast:
        pred = model(returns[:, :n], states[:, :n], actions[:, :n], timesteps[:, :n], chunk=True)
    loss = masked_mse(pred.float(), chunks(actions, h), chunks(mask, h))
    opt.zero_grad(set_to_none=True)
    loss.backward()
    drop_unused(model.human)
    torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
    opt.step()
    return loss.item()


def drop_unused(part: torch.nn.Module) -> None:
    """A batch without human drivers leaves the flag weights untouched: their zero gradient is dropped, so
    neither the clipping norm nor the optimiser sees them (a model trained on automated traffic alone
    is then, to the bit, the one trained without the flags)."""
    for p in part.parameters():
        if p.grad is not None and not p.grad.any():
            p.grad = None


def fine_tune(out: Path, sample, steps: int, learning_rate: float, cfg: TrainConfig, seed: int,
              info_update: dict, progress: bool = True) -> dict:
    """Continue training the model of run folder `out` for `steps` steps on `sample(rng)` batches, with a
    fresh AdamW at a constant learning rate, then replace its checkpoint (its info updated with
    `info_update`, its losses continued). Seeded by `seed` alone, so a rerun from the same checkpoint
    ends with the same weights."""
    ck = out / "checkpoint"
    device = pick_device(cfg.device)
    model, norm, info = load_model(out, device)
    for_training(model, device)
    losses = read_losses(ck)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    opt = torch.optim.AdamW(model.parameters(), lr=learning_rate, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    autocast = autocast_for(device, cfg.precision)
    iteration = max((i for _, i, _, _ in losses), default=-1) + 1
    model.train()
    for _ in tqdm(range(steps), unit="step", disable=None if progress else True, desc="fine-tune"):
        loss = train_step(model, opt, sample(rng), norm, device, cfg, autocast)
        losses.append((len(losses) + 1, iteration, loss, learning_rate))
    info = {**info, **info_update}
    save_checkpoint(ck, model, opt, sched, info, rng, losses)
    write_losses(out, losses)
    plot_losses(out, losses)
    return info


def _resume(ck: Path, out: Path, model, opt, sched, rng, resolved_config: dict, data: Dataset):
    info = json.loads((ck / "model.json").read_text())
    info["config"] = _with_defaults(info["config"])
    if _without_iterations(info["config"]) != _without_iterations(resolved_config):
        differ = sorted(k for k in set(info["config"]) | set(resolved_config)
                        if info["config"].get(k) != resolved_config.get(k))
        raise ConfigError(f"{out} holds a training run with a different config (differs in: {', '.join(differ)}); "
                          f"choose another --out or remove it")
    _check_longer(out, info, resolved_config)
    if info["dataset_checksums"] != [s["checksum"] for s in data.manifest["shards"]]:
        raise ConfigError(f"{out} was trained on a different dataset; choose another --out or remove it")
    load_weights(model, load_file(ck / "model.safetensors"))
    tensors = load_file(ck / "optimizer.safetensors")
    torch.set_rng_state(tensors.pop("torch_rng"))
    meta = json.loads((ck / "training.json").read_text())
    _load_optimizer(opt, tensors, meta)
    sched.load_state_dict(meta["scheduler"])
    rng.bit_generator.state = meta["numpy_rng"]
    return info["iterations_done"], read_losses(ck), Normaliser.from_json(info["normaliser"])


def _with_defaults(config: dict) -> dict:
    """A stored config with the model and train settings added since it was written at their defaults
    (which leave training as it was), so that a run from before them can still be resumed."""
    filled = dict(config)
    for section, cls in (("model", DTConfig), ("train", TrainConfig)):
        if isinstance(filled.get(section), dict):
            filled[section] = {**asdict(cls()), **filled[section]}
    return filled


def _without_iterations(config: dict) -> dict:
    """The resolved config less `train.iterations`: a run may be continued with more of them."""
    train = config.get("train")
    if not isinstance(train, dict):
        return config
    return {**config, "train": {k: v for k, v in train.items() if k != "iterations"}}


def _check_longer(out: Path, info: dict, resolved_config: dict) -> None:
    """Raising `train.iterations` continues a run: after warm-up the learning rate is constant, so the
    steps added are those a run with the larger count would have made. Fewer iterations than done, or
    more on a model DAgger has fine-tuned since, cannot be had from this checkpoint."""
    asked = (resolved_config.get("train") or {}).get("iterations")
    held = (info["config"].get("train") or {}).get("iterations")
    if asked is None or asked == held:
        return
    if asked < info["iterations_done"]:
        raise ConfigError(f"{out} holds {info['iterations_done']} training iterations, more than the "
                          f"{asked} asked for; choose another --out or remove it")
    if info.get("dagger_rounds_done", 0):
        raise ConfigError(f"{out} holds a model fine-tuned by DAgger rounds; its offline training cannot be "
                          f"continued: choose another --out or remove it")


def write_losses(out: Path, losses: list[tuple[int, int, float, float]]) -> None:
    tmp = out / ".loss.csv.tmp"
    with open(tmp, "w") as fh:
        fh.write("step,iteration,loss,learning_rate\n")
        fh.writelines(f"{s},{i},{loss!r},{lr!r}\n" for s, i, loss, lr in losses)
    os.replace(tmp, out / "loss.csv")


def read_losses(out: Path) -> list[tuple[int, int, float, float]]:
    path = out / "loss.csv"
    if not path.is_file():
        return []
    rows = path.read_text().splitlines()[1:]
    return [(int(a), int(b), float(c), float(d)) for a, b, c, d in (r.split(",") for r in rows)]


def plot_losses(out: Path, losses: list[tuple[int, int, float, float]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    steps = np.array([s for s, *_ in losses])
    values = np.array([loss for _, _, loss, _ in losses])
    ax.plot(steps, values, lw=0.5, alpha=0.4, label="per step")
    width = max(1, len(values) // 50)
    if len(values) >= width:
        smooth = np.convolve(values, np.ones(width) / width, mode="valid")
        ax.plot(steps[width - 1:], smooth, lw=1.5, label=f"mean of {width} steps")
    ax.legend()
    ax.set_yscale("log")
    ax.set_xlabel("training step")
    ax.set_ylabel("action MSE [(m/s²)²]")
    ax.set_title("training loss")
    fig.tight_layout()
    fig.savefig(out / "loss.png", dpi=120)
    plt.close(fig)
