"""Initialising a network's variables."""

import functools

import jax

# An init runs once, so XLA's optimisation passes buy nothing there; compiling without them
# takes about half the time (the small DRN: ~17 s against ~34 s on a 2-core CPU) and gives the
# same values to float32 round-off.
_UNOPTIMISED = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def init_variables(model, key: jax.Array, *args, **kwargs) -> dict:
    """`model.init(key, *args, **kwargs)`, jitted (eagerly, each of its hundreds of ops would
    compile on its own) and compiled without XLA's optimisation passes. A model with a
    `for_init` (the DRN) is initialised as that canonical model: the same variables, and one
    program for all models that share them; one with `init_parts` (the DRN) part by part, each
    part's program shared by every model with that part."""
    model = model.for_init() if hasattr(model, "for_init") else model
    parts = model.init_parts(*args) if hasattr(model, "init_parts") and not kwargs else [(model, args)]
    variables: dict = {}
    for module, inputs in parts:
        init = jax.jit(functools.partial(module.init, **kwargs))
        part = init.lower(key, *inputs).compile(_UNOPTIMISED)(key, *inputs)
        for collection, tree in part.items():
            variables.setdefault(collection, {}).update(tree)
    return variables
