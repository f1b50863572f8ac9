"""Trained checkpoints back as networks: one DRN with what it was trained with (its RAFT, its
normal net), or the members of a deep ensemble. `jaxmvd predict`, `evaluate.py` and the studies
all load through here.

A WORKDIR's DRN checkpoint is WORKDIR/checkpoints_joint when the run had a joint stage (it holds
RAFT and the DRN together), else WORKDIR/checkpoints. Weight folders its meta names are resolved
against the WORKDIR (`jaxmvd.checkpoint.resolve_path`), so a copied WORKDIR loads.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from jaxmvd.checkpoint import Checkpointer, drn_model, read_calibration, resolve_path, split_variables
from jaxmvd.models import DRN, RAFT
from jaxmvd.models.normal_net import NormalNet
from jaxmvd.models.raft import load_orbax_variables
from jaxmvd.pipeline import RaftFlow, check_gate, make_refiner, post_settings


def _weights(stored: str, workdir: Path, what: str) -> Path:
    """The weight folder a checkpoint's meta names, which must exist."""
    path = resolve_path(stored, workdir)
    if not path.exists():
        raise FileNotFoundError(f"{what} not found at {path} (named by the checkpoint in {workdir})")
    return path


def load_normal_network(meta: dict, workdir: Path) -> tuple[NormalNet, dict] | None:
    """(model, variables) of the normal net a DRN checkpoint's meta names, or None if it has none."""
    info = meta.get("data", {}).get("normal_net")
    if not info:
        return None
    ckpt = Checkpointer(_weights(info["weights"], workdir, "the normal net's checkpoint"))
    variables, saved = ckpt.restore_variables()
    ckpt.close()
    return NormalNet(widths=tuple(saved["widths"])), variables


def _drn_checkpoint(workdir: Path) -> tuple[Checkpointer, bool]:
    joint_dir = Path(workdir) / "checkpoints_joint"
    if joint_dir.is_dir():
        ckpt = Checkpointer(joint_dir)
        if ckpt.latest_step() is not None:
            return ckpt, True
        ckpt.close()
    drn_dir = Path(workdir) / "checkpoints"
    if not drn_dir.is_dir():
        raise FileNotFoundError(f"{workdir} holds no DRN checkpoint (no {drn_dir}): a training WORKDIR "
                                "or the output of `jaxmvd convert --drn` is needed")
    return Checkpointer(drn_dir), False


def load_trained(workdir: Path, step: int | None = None, raft: bool = True):
    """(DRN for evaluation, variables, meta, RaftFlow or None) of the checkpoint `step` (default:
    the latest). The RAFT is the one the DRN was trained with, if its flow was RAFT's (the joint
    checkpoint holds both); `raft=False` skips loading it (another RAFT will replace it). The
    checkpoint's sigma calibration, if it has one for this step, is meta["sigma_calibration"]."""
    workdir = Path(workdir)
    ckpt, joint = _drn_checkpoint(workdir)
    latest = step is None
    step = ckpt.latest_step() if latest else step
    try:
        variables, meta = ckpt.restore_variables(step)
    finally:
        ckpt.close()
    # (an earlier step than the calibrated one, asked for by number, is silently raw)
    calibration = read_calibration(ckpt.directory, step, warn=latest)
    if calibration is not None:
        meta["sigma_calibration"] = calibration
    if joint:
        raft_variables, variables = split_variables(variables)
    r = meta["data"].get("raft")
    if not (r and raft):
        return drn_model(meta, evaluation=True), variables, meta, None
    if not joint:
        weights = _weights(r["weights"], workdir, "the RAFT weights")
        if r["from_checkpoint"]:
            flow_ckpt = Checkpointer(weights)
            raft_variables, _ = flow_ckpt.restore_variables()
            flow_ckpt.close()
        else:
            raft_variables = load_orbax_variables(weights, r["variant"])
    return (drn_model(meta, evaluation=True), variables, meta,
            RaftFlow(RAFT(r["variant"]), raft_variables, r["eval_iters"]))


@dataclass
class Member:
    """One trained checkpoint, ready to run: its DRN, variables, meta, RAFT (or None) and normal net."""

    workdir: Path
    model: DRN
    variables: dict
    meta: dict
    raft: RaftFlow | None
    normal_network: tuple | None
    calibrated: bool = True  # apply the checkpoint's post-hoc sigma scale (False: raw sigma)
    keep_triangulation: float | None = None  # the triangulation gate; None: the checkpoint's own
    # The weight of the triangulation's error in sigma; None: the checkpoint's own (its sigma
    # scale was fitted with it; the studies set 0 to see the network's own sigma).
    triangulation_error_weight: float | None = None

    @property
    def flow(self) -> str:
        return self.meta["data"]["flow"]

    @property
    def size(self) -> tuple[int, int]:
        return tuple(self.meta["data"]["size"])

    @property
    def normal_source(self) -> str:
        return self.meta["data"]["normals"]

    @property
    def sigma_relative(self) -> bool:
        """True where the log-scale is that of the relative error (sigma / depth)."""
        return self.meta["optim"].get("loss_error") == "relative"

    @property
    def sigma_scale(self) -> float:
        """The factor for this member's sigma: its checkpoint's calibration (1 when it has none,
        or with calibrated=False)."""
        c = self.meta.get("sigma_calibration")
        return float(c["sigma_scale"]) if (c and self.calibrated) else 1.0

    @property
    def triangulation_gate(self) -> float:
        """The relative error below which the triangulated depth is kept
        (`jaxmvd.pipeline.keep_triangulation`): the override, else the checkpoint's (0: off)."""
        if self.keep_triangulation is not None:
            return float(self.keep_triangulation)
        return float(self.meta["model"].get("keep_triangulation", 0.0))  # older checkpoints: off

    @property
    def triangulation_sigma(self) -> float:
        """The weight of the triangulation's own depth error in sigma
        (`jaxmvd.pipeline.add_triangulation_error`; 0: off): the override, else the checkpoint's."""
        if self.triangulation_error_weight is not None:
            return float(self.triangulation_error_weight)
        return float(self.meta["model"].get("triangulation_sigma", 0.0))  # older checkpoints: off

    def post(self, calibrated: bool = True) -> dict:
        """This member's inference-only settings (`jaxmvd.pipeline.post_settings`): its
        triangulation gate, the triangulation's error in sigma and, with `calibrated`, its
        post-hoc sigma scale (a scalar factor: no ranking changes)."""
        return post_settings(self.triangulation_gate, self.triangulation_sigma, self.sigma_relative,
                             self.sigma_scale if calibrated else 1.0)

    def refiner(self, calibrated: bool = True):
        """`jaxmvd.pipeline.make_refiner` of this member, with `post(calibrated)` in its program."""
        return make_refiner(self.model, self.variables, normal_source=self.normal_source,
                            normal_network=self.normal_network, post=self.post(calibrated))


class EnsembleMismatch(ValueError):
    """Ensemble members trained on other flows or sizes than the first, with no option choosing."""


def load_members(workdirs, *, raft: RaftFlow | None = None, flow: str | None = None,
                 size=None, calibrated: bool = True, keep_triangulation: float | None = None) -> list[Member]:
    """The checkpoints of `workdirs`, one `Member` each (a deep ensemble when there are several).

    `raft` replaces the checkpoints' own RAFT, which is then not loaded. An ensemble runs every
    member on one flow at one size, and each member's DRN learnt its own flow's triangulations at
    its own size, so a member trained on another flow (size) than the first is refused unless
    `flow` (`size`) chooses: `EnsembleMismatch` names the WORKDIR and the option.
    `calibrated=False`: every member's sigma raw (`--no-calibration`). `keep_triangulation`
    replaces every member's triangulation gate (`--keep-triangulation`; 0: off)."""
    if keep_triangulation is not None:
        check_gate(keep_triangulation, "--keep-triangulation")
    members = []
    for workdir in workdirs:
        model, variables, meta, own_raft = load_trained(workdir, raft=raft is None)
        member = Member(Path(workdir), model, variables, meta, raft or own_raft,
                        load_normal_network(meta, workdir), calibrated, keep_triangulation)
        if members:
            first = members[0]
            for key, mine, theirs, given, option in (("flow", member.flow, first.flow, flow, "--flow"),
                                                     ("size", list(member.size), list(first.size), size,
                                                      "--size")):
                if given is None and mine != theirs:
                    raise EnsembleMismatch(f"--checkpoint {workdir} was trained with {key} {mine}, the first "
                                           f"member's {theirs}; choose one with {option}")
        members.append(member)
    return members
