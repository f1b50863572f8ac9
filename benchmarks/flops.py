"""Multiply-add FLOPs of a JAX function, counted on its jaxpr (convolutions and matmuls).

XLA's `cost_analysis()` counts a loop body once whatever its trip count (a 12-iteration RAFT
scan reads as one iteration), so the benchmarks count on the jaxpr instead: every
`conv_general_dilated` and `dot_general` at 2 FLOPs per multiply-add, times the length of
every enclosing `scan`. The same convention as `torch.utils.flop_counter.FlopCounterMode`,
which counts the PyTorch side. Elementwise work, gathers and reductions are not counted: in
RAFT and the DRN they are a few percent of the time (docs/benchmarks.md).
Both branches of a `cond` are counted (an upper bound); a `while_loop` counts its body once.
"""

from __future__ import annotations

import math

import jax
from jax.extend import core as jcore


def _conv_flops(eqn) -> float:
    rhs, out = eqn.invars[1].aval, eqn.outvars[0].aval
    out_channel_dim = eqn.params["dimension_numbers"].rhs_spec[0]
    per_output = math.prod(rhs.shape) / rhs.shape[out_channel_dim]  # kh * kw * cin / groups
    return 2.0 * math.prod(out.shape) * per_output


def _dot_flops(eqn) -> float:
    (contract, _), _ = eqn.params["dimension_numbers"]
    lhs = eqn.invars[0].aval
    depth = math.prod(lhs.shape[i] for i in contract)
    return 2.0 * math.prod(eqn.outvars[0].aval.shape) * depth


def jaxpr_flops(jaxpr, multiplier: float = 1.0) -> float:
    total = 0.0
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "conv_general_dilated":
            total += multiplier * _conv_flops(eqn)
        elif name == "dot_general":
            total += multiplier * _dot_flops(eqn)
        else:
            inner = multiplier * (eqn.params["length"] if name == "scan" else 1)
            for value in eqn.params.values():
                for sub in value if isinstance(value, (list, tuple)) else (value,):
                    if isinstance(sub, jcore.ClosedJaxpr):
                        total += jaxpr_flops(sub.jaxpr, inner)
                    elif isinstance(sub, jcore.Jaxpr):
                        total += jaxpr_flops(sub, inner)
    return total


def count_flops(fn, *args) -> float:
    """FLOPs of fn(*args) (args may be arrays or ShapeDtypeStructs; nothing is computed)."""
    return jaxpr_flops(jax.make_jaxpr(fn)(*args).jaxpr)
