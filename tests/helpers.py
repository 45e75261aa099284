"""Helpers shared by test modules."""

import pytest

from srf.errors import InputError


def one_line_error(fn, *args, match=None, **kw) -> str:
    """Call fn, expect an InputError whose message matches and is one non-empty line; return it."""
    with pytest.raises(InputError, match=match) as ei:
        fn(*args, **kw)
    msg = str(ei.value)
    assert msg and "\n" not in msg
    return msg
