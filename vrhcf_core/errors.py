"""The one error base of vrhcf_core, and the rule for raising.

Rule: an exception means the *caller* gave something unusable (a malformed cloud, an
out-of-range setting, a weights file of another architecture, an unreadable dataset) and can fix
it. Each boundary raises its own subclass of `VrhcfError` with a message naming the field and
the valid range. A registration that runs but cannot be trusted is never an exception: it is a
result with `converged=False` and a `reason`. `VrhcfError` is a `ValueError`, so callers that
only know Python's conventions still catch it; msg_adapters follows the same rule with its own
`ValueError` subclasses (it does not depend on vrhcf_core).
"""

__all__ = ['VrhcfError']


class VrhcfError(ValueError):
    """Base of every error vrhcf_core raises for unusable input or configuration."""
