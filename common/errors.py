"""The small exception hierarchy for faults.

Expected outcomes (a solver that did not converge, a late message) are *not* exceptions: they are
returned as status values. Exceptions are for faults and for invalid outside input.
"""


class ScdmpcError(Exception):
    """Base class of every fault raised by this project."""


class ConfigError(ScdmpcError):
    """A configuration file, option or scenario is invalid. The message says what and what was expected."""


class CodecError(ScdmpcError):
    """A payload could not be decoded or did not validate as the expected message type."""


class ProtocolError(ScdmpcError):
    """The distributed protocol was driven in a way it does not support (a programming fault)."""
