"""Tests of torchhand.runtime's torchrun helpers without a process group (the two-process run is in test_evaluate,
slow)."""

from torchhand.runtime import Place, all_gather, place_from_env, setup_distributed, shard, teardown_distributed


def test_place_from_the_environment(monkeypatch):
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    assert place_from_env() == Place(1, 0, 0, False)
    monkeypatch.setenv("WORLD_SIZE", "4")
    monkeypatch.setenv("RANK", "3")
    monkeypatch.setenv("LOCAL_RANK", "1")
    assert place_from_env() == Place(4, 3, 1, False)
    monkeypatch.setenv("WORLD_SIZE", "1")
    assert place_from_env().world_size == 1


def test_shards_cover_every_item_once_in_round_robin():
    items = list("abcdefg")
    shards = [shard(items, Place(3, r)) for r in range(3)]
    assert shards[1] == [(1, "b"), (4, "e")]
    assert sorted(i for s in shards for i, _ in s) == list(range(7))


def test_one_process_is_a_no_op(monkeypatch):
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    place, device = setup_distributed("cpu")
    assert place.world_size == 1 and device == "cpu" and not place.initialized_here
    assert all_gather(place, {"x": 1}) == [{"x": 1}]
    teardown_distributed(place)  # nothing to leave
