"""link.counts.Counts: counts by a fixed, declared set of reasons."""
import pytest

from link.counts import Counts


def test_counts_add_read_and_sum_in_declared_order():
    c = Counts(("crc", "truncated", "empty"))
    assert c.as_dict() == {"crc": 0, "truncated": 0, "empty": 0} and c.total == 0 and c.summary() == "none"
    c.add("empty")
    c.add("crc", 3)
    assert (c["crc"], c["truncated"], c["empty"], c.total) == (3, 0, 1, 4)
    assert c.sum(("crc", "truncated")) == 3 and list(c) == ["crc", "truncated", "empty"]
    assert list(c.nonzero().items()) == [("crc", 3), ("empty", 1)]  # declared order, not counting order
    assert c.summary() == "crc 3, empty 1"
    d = Counts(("crc", "truncated", "empty"))
    d.add("crc", 3)
    assert c != d
    d.add("empty")
    assert c == d


def test_merge_adds_another_counts_reason_by_reason():
    a, b = Counts(("x", "y")), Counts(("y",))
    a.add("x")
    b.add("y", 2)
    a.merge(b)
    assert a.as_dict() == {"x": 1, "y": 2}
    with pytest.raises(KeyError):
        b.merge(a)  # b does not declare x


def test_an_undeclared_reason_is_an_error_not_a_new_key():
    c = Counts(("crc",))
    with pytest.raises(KeyError, match="'crcc' is not one of the declared reasons"):
        c.add("crcc")
    with pytest.raises(KeyError):
        c.sum(("crc", "other"))
    assert c.as_dict() == {"crc": 0}
    with pytest.raises(ValueError):
        Counts(())
