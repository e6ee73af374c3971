"""Errors raised at the boundary (params constructors, CLI) before anything reaches jit."""


class ParameterError(ValueError):
    """A user-supplied parameter is outside its valid range; the message names it and the range."""

    def __init__(self, name: str, requirement: str, value=None):
        self.name = name
        self.requirement = requirement
        self.value = value
        got = "" if value is None else f" (got {value!r})"
        super().__init__(f"parameter '{name}' must be {requirement}{got}")


class UsageError(Exception):
    """Bad input that is not a numeric parameter (missing file, malformed JSON, damaged run folder, ...)."""


def check_finite(name, value):
    import math

    v = float(value)
    if not math.isfinite(v):
        raise ParameterError(name, "a finite number", value)
    return v


def check_range(name, value, lo=None, hi=None, lo_open=False, hi_open=False):
    """Validate a scalar against [lo, hi] (open ends as flagged); returns it as float."""
    v = check_finite(name, value)
    bad = False
    if lo is not None:
        bad |= v <= lo if lo_open else v < lo
    if hi is not None:
        bad |= v >= hi if hi_open else v > hi
    if bad:
        left = "(" if lo_open else "["
        right = ")" if hi_open else "]"
        lo_s = "-inf" if lo is None else f"{lo:g}"
        hi_s = "inf" if hi is None else f"{hi:g}"
        raise ParameterError(name, f"in {left}{lo_s}, {hi_s}{right}", value)
    return v


def check_int(name, value, lo, hi):
    """Validate an integer size/count/seed in [lo, hi] (bools, floats with a fraction, huge values refused)."""
    import math
    import numbers

    if isinstance(value, bool):
        raise ParameterError(name, f"an integer in [{lo}, {hi}]", value)
    if not isinstance(value, numbers.Integral):
        if isinstance(value, numbers.Real) and math.isfinite(value) and float(value).is_integer():
            value = int(value)
        else:
            raise ParameterError(name, f"an integer in [{lo}, {hi}]", value)
    if not lo <= int(value) <= hi:
        raise ParameterError(name, f"an integer in [{lo}, {hi}]", value)
    return int(value)
