"""Keys: the recipe stays the same (a changed digest rebuilds every unit of every store)."""

from doughbuild.keys import stage_key, stage_keyer


def test_the_key_recipe_is_pinned():
    assert stage_key("s", "e1/2", "c0de", "p1", {"a": "d1"}) == "596bda3217ed1ee1e2120e113bdd1b9f"
    assert stage_key("s", "e1", "c", "p", {"b": "1", "a": "2"}) == "13d418df8dd6dbec171691423f17f781"
    assert stage_key("s", "all", "c", "p", {}) == "4a8f78678e6f7e0adecc0bad5b65fe2b"


def test_a_stages_keyer_gives_its_units_keys():
    key = stage_keyer("mesh", "c0de", "p1")
    for partition, inputs in (("e1/0", {"cloud": "d"}), ("e2/1", {"b": "x", "a": "y"}), ("all", {})):
        assert key(partition, inputs) == stage_key("mesh", partition, "c0de", "p1", inputs)


def test_within_one_pass_a_file_is_stated_once(tmp_path):
    from doughbuild.keys import StatCache

    f = tmp_path / "a.bin"
    f.write_bytes(b"one")
    cache = StatCache(None)
    with cache.one_pass():
        first = cache.digest(str(f))
        f.write_bytes(b"two, longer")
        assert cache.digest(str(f)) == first  # the pass's answer: the plan sees what the stamp saw
    assert cache.digest(str(f)) != first  # outside it, stat'ed again


def test_a_file_written_again_within_a_clock_tick_is_read_again(tmp_path):
    """Same size and the same mtime (one tick of the file system's clock): only the racy
    rule tells the two contents apart."""
    import os

    from doughbuild.keys import StatCache

    f = tmp_path / "a.bin"
    f.write_bytes(b"one")
    cache = StatCache(None)
    first = cache.digest(str(f))
    tick = os.stat(f).st_mtime_ns
    f.write_bytes(b"two")
    os.utime(f, ns=(tick, tick))
    assert cache.digest(str(f)) != first
    old = tick - 5_000_000_000  # written 5 s ago: remembered, and trusted by (size, mtime)
    os.utime(f, ns=(old, old))
    second = cache.digest(str(f))
    assert str(f) in cache.entries
    f.write_bytes(b"six")
    os.utime(f, ns=(old, old))
    # an old file is trusted by its (size, mtime) and not read, as make trusts an mtime: a
    # same-size write that sets the mtime back is not seen
    assert cache.digest(str(f)) == second
