import pytest

from bera import seeding


def test_split_ranges_never_overlap():
    train = {seeding.scene_seed("train", b, i) for b in (0, 1, 7) for i in range(200)}
    test = {seeding.scene_seed("test", b, i) for b in (0, 1, 7) for i in range(200)}
    val = {seeding.scene_seed("val", b, i) for b in (0, 1, 7) for i in range(200)}
    assert not train & test and not train & val and not val & test
    assert len(train) == 600  # no collisions inside a split either
    assert all(seeding.split_of(s) == "test" for s in test)


def test_bad_seed_arguments():
    with pytest.raises(ValueError, match="unknown split"):
        seeding.scene_seed("holdout", 0, 0)
    with pytest.raises(ValueError, match="scene index"):
        seeding.scene_seed("train", 0, seeding.MAX_SCENES)
    with pytest.raises(ValueError, match="base seed"):
        seeding.scene_seed("train", -1, 0)
    with pytest.raises(ValueError, match="random stream"):
        seeding.rng(0, "nope")


def test_streams_are_independent_and_repeatable():
    a = seeding.rng(5, "layout").random(4)
    assert (a == seeding.rng(5, "layout").random(4)).all()
    assert not (a == seeding.rng(5, "trigger").random(4)).all()
