"""Checkpoints: the whole train state with orbax's CheckpointManager (one folder per step), and
what a checkpoint's meta means (the DRN it rebuilds, where its other weights are).

Each checkpoint holds the train state (parameters, optimiser state, BatchNorm statistics, step)
and a JSON `meta` item (the data position and whatever the run needs to rebuild its model).
Saving is synchronous: a run killed at any moment leaves only finished checkpoints behind
(orbax writes to a temporary folder and renames it when complete).

Weight folders a DRN checkpoint's meta names (its RAFT, its normal net) are stored relative to
the WORKDIR when they lie inside it (`portable_path`), so that a moved or copied WORKDIR loads;
`resolve_path` reads both those and absolute paths (older checkpoints, weights elsewhere).

The post-hoc sigma scale fitted after training (`jaxmvd.evaluation.refined.fit_calibration`)
lives beside the steps, in CHECKPOINT_DIR/sigma_calibration.json, with the step it was fitted
for: a checkpoint trained further has no calibration until it is fitted again.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp

from jaxmvd.models.drn import DRN

JOINT_PARTS = ("raft", "drn")  # the joint stage's variables: {"params": {"raft", "drn"}, ...}


class Checkpointer:
    def __init__(self, directory: Path, keep: int = 3):
        self.directory = Path(directory).resolve()
        options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True,
                                               enable_async_checkpointing=False)
        self.manager = ocp.CheckpointManager(self.directory, options=options, item_names=("state", "meta"))

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def save(self, step: int, state, meta: dict) -> None:
        host_state = jax.tree.map(np.asarray, state)
        self.manager.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(host_state),
                                                        meta=ocp.args.JsonSave(meta)), force=True)
        self.manager.wait_until_finished()

    def restore(self, template, step: int | None = None):
        """(state like `template`, meta) of `step` (default: the latest); None if there is none."""
        step = self.latest_step() if step is None else step
        if step is None:
            return None
        abstract = jax.tree.map(lambda x: np.zeros(np.shape(x), np.asarray(x).dtype), template)
        restored = self.manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()))
        return restored["state"], restored["meta"]

    def restore_variables(self, step: int | None = None) -> tuple[dict, dict]:
        """(Flax variables {"params", "batch_stats"}, meta) of a checkpoint, without a template."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no checkpoint in {self.directory}")
        restored = self.manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(), meta=ocp.args.JsonRestore()))
        state = restored["state"]
        variables = {"params": state["params"]}
        if state.get("batch_stats"):
            variables["batch_stats"] = state["batch_stats"]
        return variables, restored["meta"]

    def restore_meta(self, step: int | None = None) -> dict:
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no checkpoint in {self.directory}")
        return self.manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]

    def close(self) -> None:
        self.manager.close()


CALIBRATION_FILE = "sigma_calibration.json"


def write_calibration(directory: Path, step: int, calibration: dict) -> Path:
    """Store a checkpoint folder's sigma calibration for `step` (atomically)."""
    path = Path(directory) / CALIBRATION_FILE
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"step": int(step), **calibration}, indent=2) + "\n")
    tmp.replace(path)
    return path


def read_calibration(directory: Path, step: int, warn: bool = True) -> dict | None:
    """The sigma calibration of checkpoint `step` in `directory`, or None (with a warning, if
    `warn`, when the one there was fitted for another step)."""
    path = Path(directory) / CALIBRATION_FILE
    if not path.is_file():
        return None
    calibration = json.loads(path.read_text())
    if calibration.get("step") != step:
        if not warn:
            return None
        warnings.warn(f"{path} was fitted for step {calibration.get('step')}, not the loaded step {step}: "
                      "sigma is left raw", stacklevel=2)
        return None
    return calibration


def portable_path(path: Path, workdir: Path) -> str:
    """`path` as a checkpoint's meta stores it: relative to `workdir` when inside it, else absolute."""
    path, workdir = Path(path).resolve(), Path(workdir).resolve()
    try:
        return path.relative_to(workdir).as_posix()
    except ValueError:
        return str(path)


def resolve_path(stored: str, workdir: Path) -> Path:
    """The folder a meta entry of `portable_path` names, for a checkpoint in `workdir`."""
    path = Path(stored)
    return path if path.is_absolute() else Path(workdir) / path


def drn_model(meta: dict, evaluation: bool) -> DRN:
    """The DRN a checkpoint's meta describes, for training (K of training, remat as trained) or
    for evaluation (`eval_iterations` when set, never remat)."""
    m = meta["model"]
    k = m["eval_iterations"] if evaluation and m["eval_iterations"] else m["iterations"]
    return DRN(irm=m["irm"], iterations=k, config=m["width"], remat=m["remat"] and not evaluation,
               solver_steps=m.get("solver_steps", 4), solver_adjoint=m.get("solver_adjoint", "recursive"),
               depth_scale=m.get("depth_scale", "none"), global_log_scale=m.get("global_log_scale", False),
               relative_log_scale=meta["optim"]["loss_error"] == "relative")


def joint_variables(raft_variables: dict, drn_variables: dict) -> dict:
    """One variables dict of both networks, as the train core and the checkpoint hold it."""
    return {"params": {"raft": raft_variables["params"], "drn": drn_variables["params"]},
            "batch_stats": {"raft": raft_variables.get("batch_stats", {}),
                            "drn": drn_variables.get("batch_stats", {})}}


def split_variables(variables: dict) -> tuple[dict, dict]:
    """(RAFT variables, DRN variables) of `joint_variables`' dict."""
    out = []
    for part in JOINT_PARTS:
        v = {"params": variables["params"][part]}
        stats = variables.get("batch_stats", {}).get(part, {})
        if stats:
            v["batch_stats"] = stats
        out.append(v)
    return tuple(out)
