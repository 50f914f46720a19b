"""The training subcommands of `lbdsil`: train, fleet-train, experiment, export, keygen."""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path

from world_model.scenario import ScenarioRef

from .args import add_config_args, config_from_args


def cmd_train(args: argparse.Namespace) -> int:
    from training.train import TrainConfig, run

    report = run(config_from_args(TrainConfig, args))
    print(json.dumps(report))
    return 0


@dataclass(frozen=True)
class FleetTrainRun:
    out: str
    """Run directory, e.g. runs/fleet-s0 (checkpoint.pt, log.jsonl, config.json)."""
    scenario: ScenarioRef = field(default_factory=ScenarioRef)
    """The base scenario the training worlds are drawn around: TOML file and overrides."""
    seed: int = 0
    """Seed of the training run."""
    fleet_overrides: tuple[str, ...] = field(default=(), metadata={"flag": "--fleet-set", "metavar": "KEY=VALUE"})
    """Training config fields (training.fleet_train.FleetTrainConfig), e.g. --fleet-set ppo_iters=200
    --fleet-set ranges.uavs=[2,8] (repeatable)."""
    time_budget_min: float | None = None
    """Stop after this many wall minutes (None = when the iterations are done)."""
    init: str = field(default="", metadata={"metavar": "CHECKPOINT"})
    """Start from this fleet checkpoint ('' = from scratch)."""
    init_phase: str = field(default="ppo", metadata={"choices": ("ppo", "imitation"), "metavar": "{ppo,imitation}"})
    """With init: start PPO (no imitation), or go on imitating from the checkpoint's iteration up to
    imitation_iters (e.g. on wider ranges)."""
    threads: int = 1
    """Torch CPU threads (0 = torch's default)."""
    quiet: bool = False
    """No progress line per iteration."""

    def validate(self) -> FleetTrainRun:
        self.scenario.validate()
        if self.time_budget_min is not None and not self.time_budget_min > 0:
            raise ValueError(f"time_budget_min = {self.time_budget_min}: must be > 0")
        if self.threads < 0:
            raise ValueError(f"threads = {self.threads}: must be >= 0")
        return self


def cmd_fleet_train(args: argparse.Namespace) -> int:
    import torch

    from training.fleet_train import run

    cfg = config_from_args(FleetTrainRun, args)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)

    def show(row: dict) -> None:
        if not cfg.quiet:
            keys = ("iteration", "phase", "uavs", "sensors", "peak_aoi_s", "dead_uavs", "accuracy", "wall_s")
            print(
                " ".join(f"{k}={row[k]:.3g}" if isinstance(row.get(k), float) else f"{k}={row.get(k)}" for k in keys if k in row),
                flush=True,
            )

    budget = None if cfg.time_budget_min is None else 60.0 * cfg.time_budget_min
    run(
        cfg.scenario.load(),
        list(cfg.fleet_overrides),
        cfg.out,
        seed=cfg.seed,
        time_budget_s=budget,
        log=show,
        init=cfg.init or None,
        init_phase=cfg.init_phase,
    )
    print(f"{cfg.out}: checkpoint.pt, log.jsonl, config.json")
    return 0


def _load_signed(path: str, trusted_key: str):
    """The artifact at `path` (paper or fleet) loaded as a vehicle would with `trusted_key`."""
    from policy_runtime.artifact import load_artifact
    from policy_runtime.fleet_artifact import load_fleet_artifact
    from policy_runtime.spec import PolicySpec

    spec = PolicySpec.parse(path)
    if not spec.is_artifact:
        raise ValueError(f"--trusted-key {trusted_key}: {path} is not a .lbdpolicy artifact (only artifacts are signed)")
    return (load_fleet_artifact if spec.is_fleet else load_artifact)(path, trusted_key=trusted_key)


def _export_mcap(args: argparse.Namespace) -> int:
    from sil.mcap_export import export_mcap

    if not args.session:
        raise ValueError("export mcap: give the session directory (export mcap SESSION_DIR -o F.mcap)")
    if args.onnx or args.fleet_tour or args.sign or args.trusted_key:
        raise ValueError("export mcap: --onnx, --fleet-tour, --sign and --trusted-key apply to policy exports")
    got = export_mcap(args.session, args.output)
    topics = ", ".join(f"{t} {n}" for t, n in sorted(got["messages"].items()) if t != "/mavlink")
    print(f"{args.output}: {got['messages'].get('/mavlink', 0)} MAVLink frames of {got['records']} records; {topics}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    if args.source == "mcap":
        return _export_mcap(args)
    if args.session:
        raise ValueError(f"export {args.source} {args.session}: a second path is only for 'export mcap SESSION_DIR'")
    from training.fleet_rollout import read_fleet_checkpoint
    from training.loading import checkpoint_path

    if args.trusted_key:
        if not args.sign:
            raise ValueError(
                f"--trusted-key {args.trusted_key}: the written artifact is checked against it, so give --sign KEY.pem too"
            )
        from policy_runtime.artifact_signing import fingerprint, load_private_key, load_public_key

        have, want = fingerprint(load_private_key(args.sign).public_key()), fingerprint(load_public_key(args.trusted_key))
        if have != want:  # before the export's work: this artifact would be refused where that key is trusted
            raise ValueError(f"--sign {args.sign} is the key {have}, not the trusted key {args.trusted_key} ({want})")
    if args.source.endswith(".lbdpolicy"):
        if not args.sign:
            raise ValueError(f"{args.source} is already an artifact: give --sign KEY.pem to write a signed copy of it")
        if args.onnx or args.fleet_tour:
            raise ValueError(f"{args.source} is already an artifact: --onnx and --fleet-tour apply to checkpoints")
        from training.export import sign_artifact

        manifest = sign_artifact(args.source, args.output, args.sign)
        print(f"{args.output}: signed copy of {args.source} ({manifest['algorithm']}; manifest and members unchanged)")
    elif read_fleet_checkpoint(checkpoint_path(args.source)) is not None:
        from training.export import export_fleet

        manifest = export_fleet(checkpoint_path(args.source), args.output, tour=args.fleet_tour or None, sign=args.sign or None)
        r = manifest["ranges"]
        print(
            f"{args.output}: fleet policy (entity layout v{manifest['entity_layout']['version']}) for "
            f"{r['uavs'][0]}-{r['uavs'][1]} UAVs, {r['sensors'][0]}-{r['sensors'][1]} sensors, area radius "
            f"{r['area_radius_m'][0]:g}-{r['area_radius_m'][1]:g} m, eta_le {r['eta_le'][0]:g}-{r['eta_le'][1]:g}; "
            f"tour {manifest['targets']['tour']}; "
            f"TorchScript + ONNX (max |diff| {manifest['onnx']['max_abs_diff']:.1e})"
        )
    else:
        from training.export import export_policy

        manifest = export_policy(args.source, args.output, onnx=args.onnx, sign=args.sign or None)
        print(
            f"{args.output}: {manifest['algorithm']} actor, obs layout v{manifest['obs_layout']['version']} "
            f"({manifest['obs_dim']} features), {len(manifest['actions']['names'])} actions, "
            f"scenario {manifest['scenario']['name']} (digest {manifest['scenario_digest']}), "
            f"from {manifest['source']['checkpoint']}"
            + (f"; ONNX too (max |logit diff| {manifest['onnx']['max_abs_diff']:.1e})" if "onnx" in manifest else "")
        )
    if args.sign:
        from policy_runtime.artifact_signing import fingerprint, load_private_key

        fp = fingerprint(load_private_key(args.sign).public_key())
        if args.trusted_key:
            _load_signed(args.output, args.trusted_key)  # read back as a vehicle trusting that key would
        print(f"  signed by {fp} (manifest.sig)" + (f"; verified with {args.trusted_key}" if args.trusted_key else ""))
    return 0


def cmd_keygen(args: argparse.Namespace) -> int:
    from policy_runtime.artifact_signing import write_key_pair

    priv, pub, fp = write_key_pair(args.private)
    print(f"{priv}: Ed25519 private key (mode 0600) for `lbdsil export --sign`; keep it off the vehicles")
    print(f"{pub}: its public key {fp}, for `--trusted-key` where artifacts are loaded")
    return 0


def cmd_experiment(args: argparse.Namespace) -> int:
    from training.experiment import ExperimentConfig, run

    cfg = config_from_args(ExperimentConfig, args)
    summary = run(cfg)
    print(Path(cfg.out, "summary.md").read_text() if summary else "")
    return 0


def add_training_parsers(sub, command: str | None) -> None:
    """train, fleet-train, experiment, export, keygen."""
    p = sub.add_parser("train", help="train a multi-agent policy")
    if command == "train":  # flags from TrainConfig (importing it loads torch: only when needed)
        from training.train import TrainConfig

        add_config_args(p, TrainConfig)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("fleet-train", help="train the fleet policy (target-level MAPPO-TM, entity encoder)")
    add_config_args(p, FleetTrainRun)
    p.set_defaults(func=cmd_fleet_train)

    p = sub.add_parser("experiment", help="train every algorithm x seed at one budget, evaluate, summarise")
    if command == "experiment":
        from training.experiment import ExperimentConfig

        add_config_args(p, ExperimentConfig)
    p.set_defaults(func=cmd_experiment)

    _add_export_parsers(sub)


def _add_export_parsers(sub) -> None:
    """export, keygen."""
    p = sub.add_parser(
        "export",
        help="export a run's actor to a self-contained .lbdpolicy artifact; "
        "'export mcap SESSION_DIR -o F.mcap': a session's recording as MCAP",
    )
    p.add_argument(
        "source",
        help="runs/NAME (its best.pt) or path/to/checkpoint.pt; or X.lbdpolicy with --sign "
        "(a signed copy of an exported artifact); or mcap",
    )
    p.add_argument("session", nargs="?", default="", help="with 'mcap': the session directory (lbdsil launch --out)")
    p.add_argument("-o", "--output", required=True, help="artifact path, e.g. policies/NAME.lbdpolicy (or F.mcap)")
    p.add_argument("--onnx", action="store_true", help="also store the actor as ONNX (needs onnx, onnxruntime)")
    p.add_argument(
        "--fleet-tour",
        choices=["tspn", "cycle", "best"],
        default="",
        help="fleet checkpoints: the shared tour the artifact flies (targets.tour; default: the checkpoint's)",
    )
    p.add_argument(
        "--sign",
        default="",
        metavar="KEY.pem",
        help="sign the artifact with this Ed25519 private key (PEM, mode 0600; see lbdsil keygen)",
    )
    p.add_argument(
        "--trusted-key",
        default="",
        metavar="FILE",
        help="with --sign: the public key (PEM) the vehicles trust; a signing key that is not its pair "
        "is refused, and the written artifact is verified with it",
    )
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("keygen", help="write a new Ed25519 key pair for signing artifacts")
    p.add_argument(
        "private",
        metavar="PRIVATE.pem",
        help="private key to write (mode 0600); the public key goes next to it as PRIVATE.pub.pem",
    )
    p.set_defaults(func=cmd_keygen)
