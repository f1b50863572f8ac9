"""Official checkpoints as a WORKDIR that `--checkpoint` accepts (`jaxmvd convert --drn`)."""

from __future__ import annotations

from pathlib import Path

from jaxmvd.checkpoint import Checkpointer, portable_path

# The reference's inference setup (REFERENCE §5, DESIGN "IRM variants"): the surrogate IRM,
# trained with K = 5 and run with K = 7, the absolute-error Laplace loss, 240x320, RAFT flow.
REFERENCE_META = {
    "model": {"irm": "surrogate", "iterations": 5, "eval_iterations": 7, "width": "reference",
              "remat": False, "depth_scale": "none"},  # metric inputs, as the authors trained it
    "optim": {"loss": "laplace", "loss_error": "absolute"},
    "baseline": {"window": 7, "weighting": "inverse_residual"},
}


def convert_reference_drn(ckpt_path, out_dir, raft_dir=None, raft_variant: str = "large",
                          normals: str = "tri_depth", raft_iters: int = 12) -> Path:
    """Write the reference `drn.ckpt` (and the RAFT converted to `raft_dir`, if any) as
    OUT/checkpoints/0 with the meta `load_trained` reads. Returns OUT."""
    from jaxmvd.models.drn import load_reference_checkpoint

    variables = load_reference_checkpoint(ckpt_path)
    out = Path(out_dir).resolve()
    raft = None if raft_dir is None else {"variant": raft_variant, "eval_iters": raft_iters,
                                          "weights": portable_path(raft_dir, out), "from_checkpoint": False}
    meta = {**REFERENCE_META, "data": {"normals": normals, "flow": "raft" if raft else "dis",
                                       "size": [240, 320], "raft": raft},
            "converted_from": str(Path(ckpt_path).resolve())}
    ckpt = Checkpointer(out / "checkpoints", keep=1)
    ckpt.save(0, {"params": variables["params"], "batch_stats": variables.get("batch_stats", {}), "step": 0},
              meta)
    ckpt.close()
    return out
