"""Who an error belongs to: a refused request (the user's input) or a failure of flexctrl itself.

A model file, an option or an argument that cannot be used is refused at the
public boundary with :class:`RequestError` (a :class:`ValueError`, so code
that catches ``ValueError`` keeps working), one line naming the parameter,
file, key or value and what was expected.  Everything else that goes wrong —
a LAPACK failure, an implicit step that does not converge, a bug — is not the
user's mistake, and the command line reports it as an internal error
(:mod:`flexctrl.cli`).
"""

from __future__ import annotations

__all__ = ["RequestError"]


class RequestError(ValueError):
    """The user's request (an argument, option or model-file value) cannot be carried out, with the reason."""
