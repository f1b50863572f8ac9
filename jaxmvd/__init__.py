"""jaxmvd: multi-view depth with predicted uncertainty (Ke et al., ICRA 2021) in JAX/Flax."""

__version__ = "0.1.0"
