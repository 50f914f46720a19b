"""The training subcommands of `lbdsil`: train, fleet-train, experiment, export, keygen."""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path

from fleet_brain.targets import TOURS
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


@dataclass(frozen=True)
class ExportCommand:
    """`lbdsil export SOURCE -o F`: a run's actor as a self-contained .lbdpolicy artifact, a signed copy
    of an artifact, or (`export mcap SESSION_DIR -o F.mcap`) a session's recording as MCAP."""

    source: str = field(metadata={"positional": True})
    """runs/NAME (its best.pt) or path/to/checkpoint.pt; or X.lbdpolicy with --sign (a signed copy of
    an exported artifact); or mcap (a session's recording, SESSION the session directory)."""
    output: str = field(metadata={"aliases": ("-o",), "metavar": "FILE"})
    """Artifact path, e.g. policies/NAME.lbdpolicy (or F.mcap)."""
    session: str = field(default="", metadata={"positional": True})
    """With 'mcap': the session directory (lbdsil launch --out)."""
    onnx: bool = False
    """Also store the actor as ONNX (needs onnx, onnxruntime)."""
    fleet_tour: str = field(default="", metadata={"choices": TOURS, "metavar": "{" + ",".join(TOURS) + "}"})
    """Fleet checkpoints: the shared tour the artifact flies (targets.tour; '' = the checkpoint's)."""
    sign: str = field(default="", metadata={"metavar": "KEY.pem"})
    """Sign the artifact with this Ed25519 private key (PEM, mode 0600; see lbdsil keygen)."""
    trusted_key: str = field(default="", metadata={"metavar": "FILE"})
    """With --sign: the public key (PEM) the vehicles trust; a signing key that is not its pair is
    refused, and the written artifact is verified with it."""

    @property
    def mcap(self) -> bool:
        return self.source == "mcap"

    def validate(self) -> ExportCommand:
        if not self.source:
            raise ValueError("source = '': give the run, checkpoint or artifact to export (or mcap)")
        if not self.output:
            raise ValueError("output = '': give the file to write (-o)")
        if self.fleet_tour not in ("", *TOURS):
            raise ValueError(f"fleet_tour = {self.fleet_tour!r}: one of {', '.join(TOURS)}")
        if self.mcap:
            if not self.session:
                raise ValueError("session = '': give the session directory (export mcap SESSION_DIR -o F.mcap)")
            for name in ("onnx", "fleet_tour", "sign", "trusted_key"):
                if getattr(self, name):
                    raise ValueError(f"{name} = {getattr(self, name)!r}: applies to policy exports, not to export mcap")
            return self
        if self.session:
            raise ValueError(f"session = {self.session!r}: a second path is only for 'export mcap SESSION_DIR'")
        if self.trusted_key and not self.sign:
            raise ValueError(
                f"trusted_key = {self.trusted_key!r}: the written artifact is checked against it, so give --sign KEY.pem too"
            )
        if self.source.endswith(".lbdpolicy"):
            if not self.sign:
                raise ValueError(
                    f"source = {self.source!r}: already an artifact: give --sign KEY.pem to write a signed copy of it"
                )
            for name in ("onnx", "fleet_tour"):
                if getattr(self, name):
                    raise ValueError(
                        f"{name} = {getattr(self, name)!r}: {self.source} is already an artifact (applies to checkpoints)"
                    )
        return self


@dataclass(frozen=True)
class KeygenCommand:
    """`lbdsil keygen PRIVATE.pem`: a new Ed25519 key pair for signing artifacts."""

    private: str = field(metadata={"positional": True, "metavar": "PRIVATE.pem"})
    """Private key to write (mode 0600); the public key goes next to it as PRIVATE.pub.pem."""

    def validate(self) -> KeygenCommand:
        if not self.private:
            raise ValueError("private = '': give the private key file to write")
        return self


def _export_mcap(cfg: ExportCommand) -> int:
    from sil.mcap_export import export_mcap

    got = export_mcap(cfg.session, cfg.output)
    topics = ", ".join(f"{t} {n}" for t, n in sorted(got["messages"].items()) if t != "/mavlink")
    print(f"{cfg.output}: {got['messages'].get('/mavlink', 0)} MAVLink frames of {got['records']} records; {topics}")
    return 0


def _check_signing_key(cfg: ExportCommand) -> None:
    """Before the export's work: an artifact signed by a key that is not the trusted one's pair would be
    refused where that key is trusted."""
    from policy_runtime.artifact_signing import fingerprint, load_private_key, load_public_key

    have, want = fingerprint(load_private_key(cfg.sign).public_key()), fingerprint(load_public_key(cfg.trusted_key))
    if have != want:
        raise ValueError(f"--sign {cfg.sign} is the key {have}, not the trusted key {cfg.trusted_key} ({want})")


def cmd_export(args: argparse.Namespace) -> int:
    cfg = config_from_args(ExportCommand, args)
    if cfg.mcap:
        return _export_mcap(cfg)
    from training.fleet_rollout import read_fleet_checkpoint
    from training.loading import checkpoint_path

    if cfg.trusted_key:
        _check_signing_key(cfg)
    if cfg.source.endswith(".lbdpolicy"):
        from training.export import sign_artifact

        manifest = sign_artifact(cfg.source, cfg.output, cfg.sign)
        print(f"{cfg.output}: signed copy of {cfg.source} ({manifest['algorithm']}; manifest and members unchanged)")
    elif read_fleet_checkpoint(checkpoint_path(cfg.source)) is not None:
        from training.export import export_fleet

        manifest = export_fleet(checkpoint_path(cfg.source), cfg.output, tour=cfg.fleet_tour or None, sign=cfg.sign or None)
        r = manifest["ranges"]
        print(
            f"{cfg.output}: fleet policy (entity layout v{manifest['entity_layout']['version']}) for "
            f"{r['uavs'][0]}-{r['uavs'][1]} UAVs, {r['sensors'][0]}-{r['sensors'][1]} sensors, area radius "
            f"{r['area_radius_m'][0]:g}-{r['area_radius_m'][1]:g} m, eta_le {r['eta_le'][0]:g}-{r['eta_le'][1]:g}; "
            f"tour {manifest['targets']['tour']}; "
            f"TorchScript + ONNX (max |diff| {manifest['onnx']['max_abs_diff']:.1e})"
        )
    else:
        from training.export import export_policy

        manifest = export_policy(cfg.source, cfg.output, onnx=cfg.onnx, sign=cfg.sign or None)
        print(
            f"{cfg.output}: {manifest['algorithm']} actor, obs layout v{manifest['obs_layout']['version']} "
            f"({manifest['obs_dim']} features), {len(manifest['actions']['names'])} actions, "
            f"scenario {manifest['scenario']['name']} (digest {manifest['scenario_digest']}), "
            f"from {manifest['source']['checkpoint']}"
            + (f"; ONNX too (max |logit diff| {manifest['onnx']['max_abs_diff']:.1e})" if "onnx" in manifest else "")
        )
    if cfg.sign:
        from policy_runtime.artifact_signing import fingerprint, load_private_key

        fp = fingerprint(load_private_key(cfg.sign).public_key())
        if cfg.trusted_key:
            _load_signed(cfg.output, cfg.trusted_key)  # read back as a vehicle trusting that key would
        print(f"  signed by {fp} (manifest.sig)" + (f"; verified with {cfg.trusted_key}" if cfg.trusted_key else ""))
    return 0


def cmd_keygen(args: argparse.Namespace) -> int:
    from policy_runtime.artifact_signing import write_key_pair

    priv, pub, fp = write_key_pair(config_from_args(KeygenCommand, args).private)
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
    """export, keygen: every flag and positional from their configs."""
    p = sub.add_parser(
        "export",
        help="export a run's actor to a self-contained .lbdpolicy artifact; "
        "'export mcap SESSION_DIR -o F.mcap': a session's recording as MCAP",
    )
    add_config_args(p, ExportCommand)
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("keygen", help="write a new Ed25519 key pair for signing artifacts")
    add_config_args(p, KeygenCommand, config_file=False)
    p.set_defaults(func=cmd_keygen)
