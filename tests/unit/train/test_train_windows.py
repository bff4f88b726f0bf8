"""Training windows: frozen-feature caches of a demo store, the episode split, window draws."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from train_helpers import stage_fixtures

from lifd.data.store import EpisodeStore
from lifd.do.language import LanguageEncoder
from lifd.errors import InvalidInputError, UnknownFieldError
from lifd.look.images import images_to_tensor
from lifd.train.cache import build_frames, build_targets, module_fingerprint
from lifd.train.distributed import Dist
from lifd.train.fixture import synthetic_demo_store
from lifd.train.parts import frozen_encoder, frozen_teacher, prepare_caches
from lifd.train.windows import TrainData, split_episodes

one_thread, cfg = stage_fixtures("windows")[:2]


@pytest.fixture(scope="module")
def world(tmp_path_factory, cfg):
    root = tmp_path_factory.mktemp("windows")
    store = synthetic_demo_store(root / "demos", episodes=5, steps=7, view_every=3)
    encoder, teacher = frozen_encoder(cfg, None), frozen_teacher(cfg, None)
    caches = prepare_caches(
        cfg,
        store,
        root / "cache",
        encoder,
        teacher,
        language="hashed",
        where=Dist(),
        progress=False,
    )
    return store, encoder, teacher, caches


def test_split_is_by_episode_reproducible_and_complete():
    train, held = split_episodes(10, 0.3, seed=4)
    assert len(held) == 3
    assert sorted([*train, *held]) == list(range(10))
    again = split_episodes(10, 0.3, seed=4)
    assert np.array_equal(train, again[0])
    assert len(split_episodes(3, 0.01, seed=0)[1]) == 1  # a positive fraction holds one out
    with pytest.raises(InvalidInputError):
        split_episodes(1, 0.2, seed=0)
    with pytest.raises(InvalidInputError):
        split_episodes(5, 1.0, seed=0)


def test_frames_cache_holds_the_encoders_tokens_and_view_rows(world, cfg):
    store, encoder, _, caches = world
    demo, frames = EpisodeStore.open(store), EpisodeStore.open(caches.frames / "store")
    assert np.array_equal(frames.lengths, demo.lengths)
    with torch.no_grad():
        expect = encoder.encode(images_to_tensor(demo.read(2, "rgb"), cfg.encoder.image_size))
    assert torch.allclose(torch.from_numpy(np.array(frames.read(2, "lst"))), expect, atol=1e-5)
    rows = np.asarray(frames.read(2, "view_row"))
    has = np.asarray(demo.read(2, "has_views")) != 0
    assert np.array_equal(rows >= 0, has)
    assert list(rows[has]) == list(range(int(has.sum())))
    assert np.array_equal(np.asarray(frames.read(2, "action")), demo.read(2, "action"))


def test_targets_are_the_teachers_on_view_steps_only(world):
    _, _, teacher, caches = world
    assert caches.targets is not None
    targets = EpisodeStore.open(caches.targets / "store")
    views = EpisodeStore.open(caches.views / "store")
    mask = torch.from_numpy(np.array(targets.read(1, "target_mask")))
    steps = np.asarray(views.read(1, "step"))
    assert np.array_equal(np.flatnonzero(mask.numpy()), steps)
    expect = teacher.targets(torch.from_numpy(np.array(views.read(1, "views_lst"))))
    got = torch.from_numpy(np.array(targets.read(1, "target")))
    assert torch.allclose(got[mask], expect, atol=1e-5)
    assert not got[~mask].any()


def test_training_lst_for_the_condition_statistics(world):
    caches = world[3]
    data = TrainData(caches.frames, caches.targets, held_out=0.2, seed=0)
    frames = EpisodeStore.open(caches.frames / "store")
    every = np.concatenate([np.asarray(frames.read(int(e), "lst")) for e in data.train_episodes])
    assert torch.equal(data.train_lst(), torch.from_numpy(every))  # 28 frames <= the limit
    thinned = data.train_lst(limit=10)  # every 3rd of 28 frames
    assert thinned.shape[0] == 10
    assert torch.equal(thinned, torch.from_numpy(every[::3]))
    assert torch.equal(data.train_lst(limit=1), torch.from_numpy(every[:1]))
    with pytest.raises(InvalidInputError, match="scenes cache"):
        data.train_scenes()


def test_caches_are_reused_and_keyed_by_their_inputs(world, cfg, tmp_path):
    encoder, teacher, caches = world[1], world[2], world[3]
    store = synthetic_demo_store(tmp_path / "one", episodes=1, steps=2, view_every=1)
    calls = []

    def counting(images):
        calls.append(len(images))
        return encoder.encode(images)

    lang = LanguageEncoder(cfg.policy, backend="hashed")
    args = (cfg.encoder.image_size, lang.encode_one, lang.model_id)
    first = build_frames(store, tmp_path / "cache", counting, "weights-a", *args)
    assert sum(calls) == 1 + 2 + 2 * 3  # probe, two frames, two steps of three views
    calls.clear()
    assert build_frames(store, tmp_path / "cache", counting, "weights-a", *args) == first
    assert calls == []  # reused, nothing recomputed
    other = build_frames(store, tmp_path / "cache", counting, "weights-b", *args)
    assert other[0] != first[0]
    assert calls
    with EpisodeStore.open(store, writable=True) as s:  # new content, new cache
        s.begin_episode(s.meta(0))
        s.extend(dict(s.episode(0)))
        s.end_episode()
    grown = build_frames(store, tmp_path / "cache", counting, "weights-a", *args)
    assert grown[0] != first[0]
    assert len(EpisodeStore.open(grown[0] / "store")) == 2
    tgt = build_targets(caches.frames, caches.views, teacher.targets, module_fingerprint(teacher))
    assert tgt == caches.targets  # the same teacher finds its targets


def test_occluded_copies_follow_their_source_with_its_views_and_actions(world, cfg, tmp_path):
    store, encoder = world[0], world[1]
    lang = LanguageEncoder(cfg.policy, backend="hashed")
    args = (cfg.encoder.image_size, lang.encode_one, lang.model_id)
    plain = build_frames(store, tmp_path, encoder.encode, "k", *args)
    both = build_frames(store, tmp_path, encoder.encode, "k", *args, occluded_copies=2)
    assert both[0] != plain[0]  # another cache, keyed by the copies
    again = build_frames(store, tmp_path / "again", encoder.encode, "k", *args, occluded_copies=2)
    demo = EpisodeStore.open(store)
    frames, views = EpisodeStore.open(both[0] / "store"), EpisodeStore.open(both[1] / "store")
    ref = EpisodeStore.open(again[0] / "store")
    plain_frames = EpisodeStore.open(plain[0] / "store")
    assert len(frames) == len(views) == 3 * len(demo)
    for i in range(len(frames)):
        source, copy = divmod(i, 3)
        assert (frames.meta(i)["source"], frames.meta(i)["occluded"]) == (source, copy)
        assert np.array_equal(views.read(i, "views_lst"), views.read(3 * source, "views_lst"))
        for name in ("action", "proprio", "view_row"):
            assert np.array_equal(frames.read(i, name), plain_frames.read(source, name))
        lst = np.asarray(frames.read(i, "lst"))
        assert np.array_equal(lst, ref.read(i, "lst"))  # the masks are reproducible
        clean = np.asarray(plain_frames.read(source, "lst"))
        if copy == 0:
            assert np.array_equal(lst, clean)
        else:  # masked images encode differently (a fraction 0 draw on every step is ~0)
            assert not np.allclose(lst, clean)
    with pytest.raises(InvalidInputError, match="occluded_copies"):
        build_frames(store, tmp_path, encoder.encode, "k", *args, occluded_copies=-1)


def test_the_split_keeps_copies_with_their_source_and_holds_out_clean_episodes(world, cfg):
    store, encoder = world[0], world[1]
    lang = LanguageEncoder(cfg.policy, backend="hashed")
    root = store.parent / "copies"
    frames, _ = build_frames(
        store, root, encoder.encode, "k", cfg.encoder.image_size, lang.encode_one, "h",
        occluded_copies=1,
    )  # fmt: skip
    data = TrainData(frames, held_out=0.4, seed=3)
    train, held = split_episodes(5, 0.4, seed=3)  # what 5 demos without copies split into
    assert list(data.train_episodes) == sorted([*(2 * train), *(2 * train + 1)])
    assert list(data.held_out_episodes) == list(2 * held)


def test_a_store_without_the_schema_fields_is_refused(tmp_path, world, cfg):
    from lifd.data.store import Field

    with EpisodeStore.create(tmp_path / "bare", [Field("rgb", "u8", (8, 8, 3))]) as s:
        s.begin_episode({})
        s.append({"rgb": np.zeros((8, 8, 3), np.uint8)})
        s.end_episode()
    lang = LanguageEncoder(cfg.policy, backend="hashed")
    with pytest.raises(UnknownFieldError, match="proprio"):
        build_frames(tmp_path / "bare", tmp_path, world[1].encode, "k", 28, lang.encode_one, "h")


def test_windows_are_reproducible_per_step_and_rank_and_stay_in_training_episodes(world):
    caches = world[3]
    data = TrainData(caches.frames, caches.targets, held_out=0.4, seed=3)
    a, b = data.sample(6, 4, step=5), data.sample(6, 4, step=5)
    assert torch.equal(a.lst, b.lst)
    assert torch.equal(a.episode, b.episode)
    other = data.sample(6, 4, step=5, rank=1)
    assert not (torch.equal(other.episode, a.episode) and torch.equal(other.start, a.start))
    for step in range(20):
        eps, starts = data.draw(6, 4, step)
        assert set(eps.tolist()) <= set(data.train_episodes.tolist())
        assert (starts >= 0).all()
        assert (starts + 4 <= data.lengths[eps]).all()
    n, d = a.lst.shape[-2:]
    assert a.lst.shape == (6, 4, n, d)
    assert a.target is not None
    assert a.target_mask is not None
    assert a.target_mask.shape == (6, 4)
    assert a.language.shape[:2] == (6, 4)
    assert torch.equal(a.episode_start[:, 0], a.start == 0)
    assert not a.episode_start[:, 1:].any()
    frames = EpisodeStore.open(caches.frames / "store")
    e, s = int(a.episode[0]), int(a.start[0])
    assert np.array_equal(a.lst[0].numpy(), frames.read(e, "lst", s, s + 4))


def test_short_episodes_give_padded_windows_and_normalizer_centres_actions(world):
    caches = world[3]
    data = TrainData(caches.frames, caches.targets, held_out=0.2, seed=0)
    long = data.sample(3, 10, step=0)  # episodes have 7 steps
    assert long.valid[:, :7].all()
    assert not long.valid[:, 7:].any()
    assert not long.target_mask[:, 7:].any()
    whole = data.episodes_whole(data.train_episodes)
    norm = data.normalizer()
    acts = norm.action(whole.action[whole.valid])
    assert torch.allclose(acts.mean(0), torch.zeros(acts.shape[1]), atol=1e-4)
    assert torch.allclose(norm.unaction(acts), whole.action[whole.valid], atol=1e-5)


def test_chunk_targets_are_later_actions_rebased_onto_the_steps_own_tcp(world):
    caches = world[3]
    frames = EpisodeStore.open(caches.frames / "store")
    c, tcp = 3, 6
    data = TrainData(caches.frames, held_out=0.2, seed=0, chunk=c, tcp_index=tcp)
    episode = int(data.train_episodes[0])
    act = torch.from_numpy(np.array(frames.read(episode, "action")))  # (7, A), coded relative
    prop = torch.from_numpy(np.array(frames.read(episode, "proprio")))
    batch = data.gather(np.array([episode]), np.array([3]), 4)  # steps 3..6, and 7 is padding
    assert batch.future is not None
    assert batch.future_valid is not None
    assert batch.future.shape == (1, 4, c, act.shape[1])
    for i, t in enumerate(range(3, 7)):
        for k in range(c):
            reached = t + k < 7
            assert bool(batch.future_valid[0, i, k]) == reached
            if not reached:
                assert not batch.future[0, i, k].any()
                continue
            # The same absolute target, expressed against the TCP of step t.
            expect = act[t + k].clone()
            expect[:3] += prop[t + k, tcp : tcp + 3] - prop[t, tcp : tcp + 3]
            assert torch.allclose(batch.future[0, i, k], expect, atol=1e-6)
    assert torch.equal(batch.future[:, :, 0], batch.action * batch.valid[..., None])
    # Without a TCP index the later actions come as stored; C = 1 is the action itself.
    plain = TrainData(caches.frames, held_out=0.2, seed=0, chunk=c).gather(
        np.array([episode]), np.array([0]), 2
    )
    assert plain.future is not None
    assert torch.equal(plain.future[0, 1], act[1:4])
    one = TrainData(caches.frames, held_out=0.2, seed=0).sample(2, 4, step=0)
    assert one.future is not None
    assert one.future_valid is not None
    assert torch.equal(one.future[:, :, 0], one.action * one.valid[..., None])
    assert torch.equal(one.future_valid[:, :, 0], one.valid)
    with pytest.raises(InvalidInputError, match="chunk"):
        TrainData(caches.frames, chunk=0)
