"""The batched kernels' jaxpr rewriting (internal; see README.md beside this file)."""
