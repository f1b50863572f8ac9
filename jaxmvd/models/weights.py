"""Strict import of PyTorch state dicts into Flax variable trees (shared by RAFT and the DRN)."""

from __future__ import annotations

from collections.abc import Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

# key -> (collection, Flax module path, leaf name), or None for entries without a Flax twin.
Target = Callable[[str], "tuple[str, tuple[str, ...], str] | None"]


def import_state_dict(state_dict: Mapping, target: Target, template: dict, model: str) -> dict:
    """Flax variables shaped as `template` from `state_dict` (torch tensors or arrays).

    Conv kernels go OIHW -> HWIO. Strict: a key without a place in `template`, two keys for
    one variable, a misshapen value or a missing variable raises, naming it; `model` names
    the network in the messages."""
    expected = {
        (col,) + tuple(k.key for k in path): leaf
        for col in template
        for path, leaf in jax.tree_util.tree_flatten_with_path(template[col])[0]
    }
    out: dict = {}
    seen: dict[tuple, str] = {}
    for key, value in state_dict.items():
        mapped = target(key)
        if mapped is None:
            continue
        col, path, leaf = mapped
        full = (col,) + path + (leaf,)
        name = "/".join(full)
        if full not in expected:
            raise KeyError(f"state-dict key {key!r} maps to {name}, which {model} does not have")
        if full in seen:
            raise KeyError(f"state-dict keys {seen[full]!r} and {key!r} map to the same {model} variable")
        value = np.asarray(value.detach().cpu().numpy() if hasattr(value, "detach") else value, np.float32)
        if leaf == "kernel":
            value = np.transpose(value, (2, 3, 1, 0))  # OIHW -> HWIO
        if value.shape != expected[full].shape:
            raise ValueError(f"state-dict key {key!r}: shape {value.shape} (as HWIO) does not fit "
                             f"{name} {expected[full].shape}")
        node = out
        for p in full[:-1]:
            node = node.setdefault(p, {})
        node[full[-1]] = jnp.asarray(value)
        seen[full] = key
    missing = sorted("/".join(k) for k in set(expected) - set(seen))
    if missing:
        raise KeyError(f"state dict lacks {len(missing)} {model} entries, e.g. {missing[:5]}")
    return out
