"""`dreamx-phi train-subset`'s clip selection: every N-th start, staggered phases, the cap."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace
from typing import Any, cast

import pytest

from dreamx_phi_ros.train_subset import EveryNthClip


class _Source:
    """A clip source of ``episodes`` episodes with ``starts`` clip starts each (0..starts-1)."""

    def __init__(self, episodes: int, starts: int) -> None:
        pairs = [(e, s) for e in range(episodes) for s in range(starts)]
        self.reader = SimpleNamespace(clip_starts=lambda: list(pairs))
        self.cache_key = "source"
        self._pairs = pairs

    def __getitem__(self, index: int) -> Any:
        return self._pairs[index]


def _subset(source: _Source, every: int, max_clips: int | None = None,
            stagger: bool = False) -> EveryNthClip:
    return EveryNthClip(cast(Any, source), every, max_clips, stagger=stagger)


def _starts(subset: EveryNthClip) -> dict[int, list[int]]:
    out: dict[int, list[int]] = {}
    for i in range(len(subset)):
        e, s = subset[i]
        out.setdefault(e, []).append(s)
    return out


def test_every_nth_start_keeps_phase_zero_in_every_episode() -> None:
    subset = _subset(_Source(3, 65), 16)
    assert _starts(subset) == {e: [0, 16, 32, 48, 64] for e in range(3)}
    assert subset.episodes() == [e for e in range(3) for _ in range(5)]


def test_stagger_gives_each_episode_its_own_phase() -> None:
    subset = _subset(_Source(18, 65), 16, stagger=True)
    starts = _starts(subset)
    assert starts[0] == [0, 16, 32, 48, 64]
    assert starts[5] == [5, 21, 37, 53]
    assert starts[15] == [15, 31, 47, 63]
    assert starts[16] == starts[0]
    assert starts[17] == [1, 17, 33, 49]
    # Every phase of the window appears, where the plain subset has one.
    assert {s % 16 for ss in starts.values() for s in ss} == set(range(16))


@pytest.mark.parametrize("stagger", [False, True])
def test_max_clips_caps_and_spreads_over_the_episodes(stagger: bool) -> None:
    subset = _subset(_Source(10, 65), 4, max_clips=30, stagger=stagger)
    assert len(subset) == 30
    assert set(subset.episodes()) == set(range(10))


def test_subsets_of_one_size_do_not_share_a_cache_key() -> None:
    # 5 clips per episode both ways: the trainer's cache fingerprint counts clips, so the
    # subset must name which ones.
    source = _Source(4, 65)
    plain = _subset(source, 16)
    capped = _subset(source, 8, max_clips=len(plain))
    assert len(plain) == len(capped)
    assert plain.cache_key != capped.cache_key
    assert plain.cache_key == _subset(source, 16).cache_key
    assert "source" in plain.cache_key


def test_pair_keys_follow_the_kept_clips() -> None:
    source = _Source(2, 33)
    source.pair_keys = lambda: [f"k{s}" if e == 0 else None  # type: ignore[attr-defined]
                                for e, s in source._pairs]
    subset = _subset(source, 16)
    assert subset.pair_keys() == ["k0", "k16", "k32", None, None, None]


def test_pair_start_range_keeps_every_clip_but_pairs_only_there() -> None:
    source = _Source(2, 33)
    source.pair_keys = lambda: [f"k{s}" if e == 0 else None  # type: ignore[attr-defined]
                                for e, s in source._pairs]
    subset = EveryNthClip(cast(Any, source), 16, pair_start_range=(16, 40))
    assert _starts(subset) == _starts(_subset(source, 16))  # no clip is dropped
    assert subset.pair_keys() == [None, "k16", "k32", None, None, None]
    assert subset.cache_key == _subset(source, 16).cache_key  # the same latents


@pytest.mark.parametrize(("extra", "message"), [
    (["--pairs", "2", "--pair-start-range", "30", "10"],
     "--pair-start-range 30 10: expected 0 <= FIRST <= LAST"),
    (["--pair-start-range", "10", "30"], "--pair-start-range without --pairs N"),
])
def test_a_bad_pair_start_range_is_refused_by_name(tmp_path: Path, extra: list[str], message: str,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    from dreamx_phi_ros.cli import main

    assert main(["train-subset", "teacher", "--dataset", str(tmp_path), "--config", "tiny",
                 "--out", str(tmp_path / "o"), *extra]) == 2
    assert message in capsys.readouterr().err


def test_start_range_keeps_only_those_first_frames() -> None:
    source = _Source(3, 65)
    subset = EveryNthClip(cast(Any, source), 8, start_range=(8, 40))
    assert _starts(subset) == {e: [8, 16, 24, 32, 40] for e in range(3)}
    staggered = EveryNthClip(cast(Any, source), 8, stagger=True, start_range=(8, 40))
    assert _starts(staggered)[1] == [9, 17, 25, 33]
    assert subset.cache_key != _subset(source, 8).cache_key


def test_a_reversed_start_range_is_refused_by_name(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    from dreamx_phi_ros.cli import main

    assert main(["train-subset", "teacher", "--dataset", str(tmp_path), "--config", "tiny",
                 "--out", str(tmp_path / "o"), "--start-range", "40", "8"]) == 2
    assert "--start-range 40 8: expected 0 <= FIRST <= LAST" in capsys.readouterr().err


def _view(episodes: int, starts: int, camera: str, period: float = 0.1,
          root: Path | None = None) -> EveryNthClip:
    from model.config import TrainedOnConfig

    source = _Source(episodes, starts)
    source.root = root  # type: ignore[attr-defined]
    source.pair_keys = lambda: [f"s{e}@{s}" for e, s in source._pairs]  # type: ignore[attr-defined]
    source.trained_on = TrainedOnConfig(  # type: ignore[attr-defined]
        cameras=(camera,), plan_poses="state", plan_gripper="action", frame_period_s=period)
    return _subset(source, 16)


def test_mixed_clips_join_the_sources_with_distinct_episodes_and_pairs() -> None:
    from dreamx_phi_ros.train_subset import MixedClips

    a, b = _view(2, 33, "angle"), _view(3, 17, "angle_close")
    mixed = MixedClips([a, b])
    assert len(mixed) == len(a) + len(b) == 6 + 6
    assert mixed.trained_on.cameras == ("angle",)
    assert mixed.trained_on.mixed_cameras == ("angle_close",)
    episodes = mixed.episodes()
    assert episodes[:6] == a.episodes()
    assert len(set(episodes[:6]) & set(episodes[6:])) == 0  # episode 0 of each is not one episode
    keys = mixed.pair_keys()
    assert keys[:6] == a.pair_keys()
    assert keys[6] != keys[0]  # no pair across views
    assert str(keys[6]).endswith(str(b.pair_keys()[0]))
    assert mixed.cache_key != MixedClips([b, a]).cache_key
    with pytest.raises(IndexError):
        _ = mixed[len(mixed)]


def test_views_of_one_dataset_share_its_episodes_and_are_held_out_together(
        tmp_path: Path) -> None:
    from dreamx_phi_ros.train_subset import MixedClips
    from model.data import split_by_episode

    other = _view(3, 17, "top", root=tmp_path / "other")
    top, angle = (_view(3, 17, camera, root=tmp_path / "data") for camera in ("top", "angle"))
    mixed = MixedClips([other, top, angle])  # 6 clips each: episodes 0, 1, 2 at starts 0 and 16
    episodes = mixed.episodes()
    assert episodes[6:12] == episodes[12:]  # one dataset, one numbering
    assert not set(episodes[:6]) & set(episodes[6:])  # another dataset's episode 0 is another
    # The last episode is held out: the data's episode 2, in both of its views.
    train_rows, held = split_by_episode(mixed, episodes, 1)
    assert held == [10, 11, 16, 17]
    assert not set(held) & set(train_rows)


def test_mixed_clips_refuse_sources_read_otherwise() -> None:
    from dreamx_phi_ros.train import TrainCommandError
    from dreamx_phi_ros.train_subset import MixedClips

    with pytest.raises(TrainCommandError, match="frame_period_s = 0.2"):
        MixedClips([_view(1, 17, "angle"), _view(1, 17, "angle_close", period=0.2)])


def test_a_mix_dataset_that_is_not_one_is_refused_by_name(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from dreamx_phi_ros.cli import main

    (tmp_path / "main" / "meta").mkdir(parents=True)
    (tmp_path / "main" / "meta" / "info.json").write_text("{}")
    assert main(["train-subset", "teacher", "--dataset", str(tmp_path / "main"), "--config",
                 "tiny", "--out", str(tmp_path / "o"), "--mix", str(tmp_path / "nope"),
                 "angle"]) == 2
    assert f"--mix {tmp_path / 'nope'}: no meta/info.json" in capsys.readouterr().err


def test_mix_refuses_a_side_by_side_dataset(tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    from dreamx_phi_ros.cli import main

    assert main(["train-subset", "teacher", "--dataset", str(tmp_path), "--cameras", "top",
                 "angle", "--config", "tiny", "--out", str(tmp_path / "o"), "--mix",
                 str(tmp_path), "front"]) == 2
    assert "--mix with --cameras top angle: mixed clips are single views" in capsys.readouterr().err
