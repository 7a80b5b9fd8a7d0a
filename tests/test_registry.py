"""The one registry class (sphpoisson/registry.py) and the package's extension points built on it."""

import pytest

from sphpoisson.errors import CaseError
from sphpoisson.registry import Registry


def _three():
    r = Registry("colour", key="paint.colour")
    for name in ("red", "green", "blue"):
        r.register(name, name.upper())
    return r


def test_names_items_and_iteration_keep_the_registration_order():
    r = _three()
    assert r.names() == ["red", "green", "blue"]
    assert list(r) == ["red", "green", "blue"]
    assert r.items() == [("red", "RED"), ("green", "GREEN"), ("blue", "BLUE")]
    assert r.values() == ["RED", "GREEN", "BLUE"]
    assert len(r) == 3 and "green" in r and "grey" not in r
    assert r.get("green") == "GREEN" and r["blue"] == "BLUE"


def test_an_unknown_name_is_a_case_error_naming_the_key_and_the_choices():
    r = _three()
    with pytest.raises(CaseError) as info:
        r.get("grey")
    assert str(info.value) == "paint.colour: unknown colour 'grey'; choose one of red, green, blue"
    with pytest.raises(CaseError) as info:
        r.get("grey", key="walls.colour")                  # the call site knows the key better
    assert str(info.value) == "walls.colour: unknown colour 'grey'; choose one of red, green, blue"
    bare = Registry("shade")
    bare.register("dark", 1)
    with pytest.raises(CaseError) as info:
        bare.get(["not", "hashable"])
    assert str(info.value) == "unknown shade ['not', 'hashable']; choose one of dark"


def test_a_name_registered_twice_is_refused_and_the_first_entry_stays():
    r = _three()
    with pytest.raises(ValueError, match="colour 'red' is registered twice"):
        r.register("red", "CRIMSON")
    assert r.get("red") == "RED" and len(r) == 3


def test_a_temporary_entry_is_gone_after_its_block_even_on_an_error():
    r = _three()
    with pytest.raises(RuntimeError):
        with r.temporary("grey", "GREY"):
            assert r.names()[-1] == "grey"
            raise RuntimeError
    assert "grey" not in r and r.names() == ["red", "green", "blue"]


def test_every_extension_point_is_a_registry_with_its_case_key():
    from sphpoisson import boundary, kernels, laplacians, neighbours, operators, writers
    from sphpoisson.geometry import shapes
    from sphpoisson.scene import formats
    expected = {kernels.REGISTRY: "sph.kernel", laplacians.REGISTRY: "sph.laplacian",
                operators.REGISTRY: "operators.apply", boundary.REGISTRY: "boundary.method",
                shapes.SHAPES: "domain.shape", neighbours.SEARCHES: "sph.neighbour_search",
                formats.READERS: "particles.file", writers.WRITERS: None}
    for registry, key in expected.items():
        assert isinstance(registry, Registry) and len(registry) > 0
        assert registry.key == key
        with pytest.raises(CaseError, match=f"^{key}: unknown" if key else "^unknown"):
            registry.get("no-such-name")
