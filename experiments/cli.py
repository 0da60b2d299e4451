"""`intersect`: the suite's command line. Every user error is one line on stderr and exit status 2."""
from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Sequence
from contextlib import nullcontext
from pathlib import Path

import pandas as pd

from aim.safety import envelope_warning
from dt.dataset import COLLISION_SOURCE, EXPERT_SOURCE, share_of
from experiments.config import ExperimentConfig, check_runnable, episode_counts, load_experiment
from experiments.generate import generate
from experiments.process import BACKENDS
from experiments.outputs import output_folder
from experiments.registry import BASELINES, LEARNED, known_names, make_controller, split_filter, traits
from experiments.simulate import SimulateJob, default_workers, simulate, simulate_to, worker_pool, write_csv_atomic
from experiments.tables import SUMMARY_COLUMNS, format_table, summary_table
from networks import NETWORKS
from sumo_bridge.env import EnvConfig
from sumo_bridge.errors import ConfigError, IntersectError
from sumo_bridge.scenarios import ScenarioConfig

EXIT_USER_ERROR = 2


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, not argparse's usage block
        raise ConfigError(message)


def _finite(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got '{text}'")
    return value


def _finite_non_negative(text: str) -> float:
    value = float(text)
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got '{text}'")
    return value


_finite.__name__ = _finite_non_negative.__name__ = "number"  # argparse's "invalid number value: 'x'"

CLI_STREAMS = ("test", "train", "validation")
"""The scenario streams a user may evaluate on (the others are the dataset's collision candidates and
DAgger's rollouts)."""


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--vehicles", type=int, default=5, help="vehicles per scenario (1..12)")
    p.add_argument("--scenarios", type=int, default=100, help="number of scenarios")
    p.add_argument("--seed", type=int, default=0, help="scenario seed")
    p.add_argument("--stream", default="test", help="scenario stream: 'test' (default), 'train' or 'validation'")
    _workers(p)
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--human-share", type=_finite, default=0.0,
                   help="probability that a vehicle is human-driven: SUMO's driver model moves it (default 0)")
    p.add_argument("--human-sigma", type=_finite, default=0.0,
                   help="driver imperfection of the human-driven vehicles, SUMO's sigma (default 0; SUMO's own 0.5)")


def _workers(p: argparse.ArgumentParser, what: str = "SUMO worker processes") -> None:
    p.add_argument("--workers", type=int, default=None,
                   help=f"{what} (default: all cores; with --backend ray, the cluster's CPUs)")
    p.add_argument("--backend", choices=BACKENDS, default=None,
                   help="where the workers run: 'local' processes (default) or a Ray cluster ('ray': RAY_ADDRESS, "
                        "else a local Ray instance; the ray extra)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="intersect", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    sim = sub.add_parser("simulate", help="run one controller on many scenarios, write episodes.csv")
    sim.add_argument("--network", default="four_way", help=f"one of {', '.join(NETWORKS)}")
    sim.add_argument("--controller", required=True,
                     help=f"one of {', '.join(known_names())}, or package.module:Class (a plug-in); "
                          "NAME+filter puts NAME behind the safety filter")
    sim.add_argument("--trajectories", action="store_true", help="also write trajectories.csv")
    sim.add_argument("--speed-noise", type=_finite, default=0.0,
                     help="velocity noise u_max: executed speed x (1 + u), u ~ U[-u_max, u_max] per vehicle per step")
    sim.add_argument("--net-file", default=None, help="run on this net instead of the built one")
    sim.add_argument("--model", default=None, help="trained model folder, for --controller dt or bc")
    sim.add_argument("--batch", type=int, default=100, help="episodes played at once by --controller dt")
    sim.add_argument("--target-return", type=_finite_non_negative, default=None,
                     help="initial return-to-go for --controller dt (default: mean training return)")
    sim.add_argument("--ensemble-age-weight", type=_finite, default=None,
                     help="for a --controller dt model with action chunks: weight exp(W * age) of each chunk's "
                          "prediction for the step (default: the model's model.ensemble_age_weight)")
    _common(sim)
    base = sub.add_parser("baselines", help="every baseline on both networks: episodes.csv, summary.csv")
    _common(base)
    gen = sub.add_parser("generate", help="make the offline dataset of an experiment file")
    gen.add_argument("--config", type=Path, required=True, help="experiment YAML file")
    gen.add_argument("--episodes", type=int, default=None, help="total episodes (keeps the collision share)")
    gen.add_argument("--out", type=Path, default=None, help="dataset folder (default: the config's)")
    _workers(gen)
    gen.add_argument("--no-progress", action="store_true", help="no progress bar")
    tr = sub.add_parser("train", help="train the Decision Transformer (or with --bc behaviour cloning) of an "
                                      "experiment file, on evaluate.model_share collision episodes per AIM "
                                      "episode: the model `intersect run` puts in model/")
    tr.add_argument("--config", type=Path, required=True, help="experiment YAML file")
    tr.add_argument("--dataset", type=Path, default=None, help="dataset folder (default: the config's)")
    tr.add_argument("--out", type=Path, default=None, help="run folder (default: runs/<experiment name>)")
    _workers(tr, "SUMO worker processes for selection and DAgger rollouts")
    tr.add_argument("--bc", action="store_true",
                    help="train the behaviour-cloning MLP of the bc: section with the train: section instead")
    tr.add_argument("--no-progress", action="store_true", help="no progress bar")
    imi = sub.add_parser("imitation", help="compare a trained model with AIM step by step on AIM's own runs")
    imi.add_argument("--model", required=True, help="trained model folder")
    imi.add_argument("--config", type=Path, default=None,
                     help="experiment YAML whose env, scenario, aim and dataset.expert to use (default: AIM's)")
    imi.add_argument("--scenarios", type=int, default=100, help="number of scenarios")
    imi.add_argument("--seed", type=int, default=0, help="scenario seed")
    imi.add_argument("--stream", default="test", help="scenario stream: 'test' (default), 'train' or 'validation'")
    exp = sub.add_parser("export", help="write a finished dataset as a Minari dataset (needs the minari extra)")
    exp.add_argument("--dataset", type=Path, required=True, help="dataset folder (from intersect generate)")
    exp.add_argument("--minari", required=True, metavar="ID",
                     help="Minari dataset id, e.g. intersect/four-way-aim-v0 (written under MINARI_DATASETS_PATH)")
    run = sub.add_parser("run", help="run an experiment file end to end: generate, train, evaluate, report")
    run.add_argument("config", type=Path, help="experiment YAML file, e.g. experiments/quick.yaml")
    run.add_argument("--out", type=Path, default=None, help="results folder (default: results/<experiment name>)")
    _workers(run)
    run.add_argument("--quiet", action="store_true", help="no progress output, only the summary")
    return parser


def pool_for(args: argparse.Namespace, configured: str = "local", needed: bool = True):
    """The command's worker pool: `--backend` (default: the experiment file's `backend:`) with
    `--workers`; none where the command has no work for workers (`needed` False), though a bad
    `--workers` is refused all the same."""
    backend = args.backend or configured
    workers = workers_for(args.workers, backend)
    return worker_pool(workers, backend) if needed else nullcontext()


def _warn(message: str | None) -> None:
    if message:
        print(f"intersect: warning: {message}", file=sys.stderr)


def _filter_warning(speed_noise: float, scenario: ScenarioConfig) -> str | None:
    """`envelope_warning` for a run of these scenarios (continuous flow has no headway: its gate spaces entries)."""
    return envelope_warning(speed_noise, scenario.entry_speed_mps, None if scenario.flow_s > 0 else scenario.min_headway_s)


def workers_for(requested: int | None, backend: str = "local") -> int | None:
    """The worker processes of a command: on this machine all cores by default; more than the cores is
    allowed (each pool starts only as many as it has work for) but said, since each runs a SUMO of its
    own. On Ray the pool sizes itself to the cluster (None)."""
    if requested is not None and requested < 1:
        raise ConfigError(f"--workers must be >= 1, got {requested}")
    if backend != "local":
        return requested
    cores = default_workers()
    if requested is None:
        return cores
    if requested > cores:
        _warn(f"--workers {requested} is more than the {cores} cores here; the extra SUMO processes only "
              f"compete for them")
    return requested


def _job(args: argparse.Namespace, network: str, controller: str, trajectories: bool = False,
         net_file: str | None = None, model: str | None = None) -> SimulateJob:
    env = EnvConfig(network=network, speed_noise=getattr(args, "speed_noise", 0.0))
    scen = ScenarioConfig(n_vehicles=args.vehicles, time_step_s=env.dt_s, human_share=args.human_share,
                          human_sigma=args.human_sigma)
    return SimulateJob(controller=controller, scenarios=args.scenarios, seed=args.seed, stream=args.stream,
                       env=env, scenario=scen, trajectories=trajectories, net_path=net_file, model_path=model,
                       batch=getattr(args, "batch", 100), target_return=getattr(args, "target_return", None),
                       ensemble_age_weight=getattr(args, "ensemble_age_weight", None))


def _check_stream(stream: str) -> None:
    if stream not in CLI_STREAMS:
        raise ConfigError(f"unknown scenario stream '{stream}' (known: {', '.join(CLI_STREAMS)})")


def _validate(args: argparse.Namespace) -> None:
    _check_stream(args.stream)
    ScenarioConfig(n_vehicles=args.vehicles, human_share=args.human_share, human_sigma=args.human_sigma)
    if args.out.exists() and not args.out.is_dir():
        raise ConfigError(f"cannot use {args.out} as the output folder: it is a file")


def cmd_simulate(args: argparse.Namespace) -> None:
    _validate(args)
    if args.net_file is not None and not Path(args.net_file).is_file():
        raise ConfigError(f"net file not found: {args.net_file}")
    job = _job(args, args.network, args.controller, args.trajectories, args.net_file, args.model)
    if split_filter(args.controller)[1]:
        _warn(_filter_warning(job.env.speed_noise, job.scenario))
    with output_folder(args.out) as out, pool_for(args) as pool:
        written = simulate_to(job, out, progress=not args.no_progress, pool=pool)
    print(format_table(summary_table(pd.read_csv(written, usecols=list(SUMMARY_COLUMNS)))))


def cmd_baselines(args: argparse.Namespace) -> None:
    _validate(args)
    left_out = [c for c in BASELINES if args.human_share > 0 and not traits(c).human_drivers]
    jobs = [_job(args, network, controller) for network in NETWORKS for controller in BASELINES
            if controller not in left_out]
    with output_folder(args.out) as out:
        with pool_for(args) as pool:
            frames = [simulate(job, progress=not args.no_progress, pool=pool)[0] for job in jobs]
        episodes = pd.concat(frames, ignore_index=True)
        table = summary_table(episodes)
        write_csv_atomic(episodes, out / "episodes.csv")
        write_csv_atomic(table, out / "summary.csv")
    print(format_table(table))
    if left_out:
        print(f"\nleft out, as they plan for commanded vehicles alone: {', '.join(left_out)}")
    print(f"\nwrote {out / 'episodes.csv'} and {out / 'summary.csv'}")


def cmd_generate(args: argparse.Namespace) -> None:
    cfg = load_experiment(args.config)
    out = args.out if args.out is not None else Path(cfg.dataset.out_dir)
    episode_counts(cfg, args.episodes)  # a count out of range: refused before the folder is touched
    start = time.perf_counter()
    with output_folder(out), pool_for(args, cfg.backend) as pool:
        manifest = generate(cfg, out, args.episodes, progress=not args.no_progress, pool=pool)
    seconds = time.perf_counter() - start
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    counts = manifest["episodes"]
    n_free, n_col = counts[EXPERT_SOURCE], counts[COLLISION_SOURCE]
    total = n_free + n_col
    print(f"dataset {out}: {n_free} {cfg.dataset.expert} + {n_col} collision episodes in "
          f"{len(manifest['shards'])} shards, {size / 1e6:.1f} MB; this run took {seconds:.1f} s "
          f"({total / seconds:.1f} episodes/s counting shards already there)")


def cmd_train(args: argparse.Namespace) -> None:
    from dataclasses import asdict

    from dt.train import train
    from experiments.dagger import train_with_dagger

    cfg = load_experiment(args.config)
    data = args.dataset if args.dataset is not None else Path(cfg.dataset.out_dir)
    n_aim, collision_episodes = share_of(data, cfg.evaluate.model_share)  # as `intersect run`'s model/
    start = time.perf_counter()
    rollouts = not args.bc and bool(cfg.selection.scenarios or cfg.dagger.rounds)  # what workers are for here
    with output_folder(args.out if args.out is not None else Path("runs") / cfg.name) as out, \
            pool_for(args, cfg.backend, needed=rollouts) as pool:
        if args.bc:  # as `intersect run` trains it: no selection, no DAgger
            info = train(cfg.bc, cfg.train, data, out, {"bc": asdict(cfg.bc), "train": asdict(cfg.train)},
                         progress=not args.no_progress, collision_episodes=collision_episodes)
        else:
            info = train_with_dagger(cfg.model, cfg.train, cfg.dagger, cfg.env, cfg.scenario, cfg.aim, data, out,
                                     {"model": asdict(cfg.model), "train": asdict(cfg.train)},
                                     progress=not args.no_progress, collision_episodes=collision_episodes,
                                     selection=cfg.selection, pool=pool)
    rounds = f" and {info['dagger_rounds_done']} DAgger rounds" if info.get("dagger_rounds_done") else ""
    where = out / "checkpoint"
    if "selected_iteration" in info:
        where, rounds = out / "selected", f" (chosen: iteration {info['selected_iteration']})"
    print(f"model in {where} after {info['iterations_done']} iterations{rounds}, trained on {n_aim} AIM + "
          f"{collision_episodes} collision episodes (evaluate.model_share {cfg.evaluate.model_share}); "
          f"this run took {time.perf_counter() - start:.1f} s; loss curve {out / 'loss.png'}")


def cmd_imitation(args: argparse.Namespace) -> None:
    import torch

    from experiments.imitation import imitation

    _check_stream(args.stream)
    if args.scenarios < 1:
        raise ConfigError(f"--scenarios must be >= 1, got {args.scenarios}")
    torch.set_num_threads(1)
    make_controller(LEARNED, args.model)  # a missing or unreadable model: one line, before SUMO starts
    cfg = load_experiment(args.config) if args.config is not None else ExperimentConfig()
    report = imitation(args.model, args.scenarios, env=cfg.env, aim=cfg.aim, scenario=cfg.scenario,
                       stream=args.stream, seed=args.seed, expert=cfg.dataset.expert)
    print(format_table(pd.DataFrame([report.row()])))


def cmd_export(args: argparse.Namespace) -> None:
    from experiments.export import export_minari

    made = export_minari(args.dataset, args.minari)
    print(f"Minari dataset {args.minari}: {made.total_episodes} episodes, {made.total_steps} steps, "
          f"in {made.storage.data_path}")


def cmd_run(args: argparse.Namespace) -> None:
    from experiments.run import run_experiment

    cfg = load_experiment(args.config)  # validate before anything is made
    check_runnable(cfg)
    named = (*cfg.evaluate.baselines, *cfg.evaluate.dt_controllers)
    if "III" in cfg.evaluate.tables and any(split_filter(c)[1] for c in named):  # the tables' one noisy setting
        _warn(_filter_warning(cfg.evaluate.speed_noise, cfg.scenario))
    backend = args.backend or cfg.backend
    with output_folder(args.out if args.out is not None else Path("results") / cfg.name) as out:
        run_experiment(args.config, out, workers_for(args.workers, backend), progress=not args.quiet, backend=backend)


COMMANDS = {"run": cmd_run, "simulate": cmd_simulate, "baselines": cmd_baselines, "generate": cmd_generate,
            "train": cmd_train, "imitation": cmd_imitation, "export": cmd_export}


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        COMMANDS[args.command](args)
    except IntersectError as exc:
        print(f"intersect: error: {exc}", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        print("intersect: interrupted; nothing half-written was kept (generate and train resume where they "
              "stopped when rerun)", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
