"""Task families: disjoint train/test splits, ranges, determinism (SPEC §6)."""
import math

import numpy as np
import pytest

from srl.tasks import ML10_TEST, ML10_TRAIN, CheetahVelocity, GridGoals, chebyshev_ring, make_family


def params(family, split, key):
    return [t.params[key] for t in family.tasks(split)]


def test_gridworld_rings_are_chebyshev_distance_from_the_start():
    family = make_family("gridworld/7")
    train, test = params(family, "train", "goal"), params(family, "test", "goal")
    # 7×7: ring k holds 2k + 1 cells; train {2, 6} = 5 + 13, test {3, 4, 5} = 7 + 9 + 11 (LDM's 18 / 27).
    assert (len(train), len(test)) == (18, 27)
    assert not set(train) & set(test)
    assert {chebyshev_ring(g) for g in train} == {2, 6} and {chebyshev_ring(g) for g in test} == {3, 4, 5}
    assert (2, 1) in train and (6, 0) in train and (3, 3) in test and (0, 0) not in train + test
    assert [t.id for t in family.tasks("test")] == list(range(27))


def test_gridworld_rings_are_configurable_and_checked():
    family = GridGoals(5, train_rings=[1, 4], test_rings=[2])
    assert {chebyshev_ring(g) for g in params(family, "train", "goal")} == {1, 4}
    with pytest.raises(ValueError, match="overlap"):
        GridGoals(7, train_rings=[2, 3], test_rings=[3])
    with pytest.raises(ValueError, match="subset of 1..6"):
        GridGoals(7, train_rings=[7])
    with pytest.raises(ValueError, match="non-empty"):
        GridGoals(4)  # default test rings 3..N-2 are empty for N = 4


def test_cheetah_velocity_splits_and_reward():
    family = make_family("dmc/cheetah_vel", seed=3)
    train, test = np.array(params(family, "train", "velocity")), np.array(params(family, "test", "velocity"))
    assert ((train >= 0) & (train < 0.5) | (train >= 3) & (train < 3.5)).all()
    assert ((test >= 0.5) & (test < 3)).all()
    # Both train intervals are used, in proportion to their (equal) lengths.
    assert 0.3 < (train < 0.5).mean() < 0.7
    assert CheetahVelocity.reward(2.0, 3.0) == -1.0
    np.testing.assert_allclose(CheetahVelocity.reward(np.array([0.0, 1.5]), 1.0), [-1.0, -0.5])
    with pytest.raises(ValueError, match="overlaps"):
        CheetahVelocity(train=((0.0, 1.0),), test=((0.5, 2.0),))


def test_reacher_goal_angle_split():
    family = make_family("dmc/reacher_goal", seed=4)
    train, test = np.array(params(family, "train", "angle")), np.array(params(family, "test", "angle"))
    assert ((train >= 0) & (train < 1.5 * math.pi)).all() and ((test >= 1.5 * math.pi) & (test < 2 * math.pi)).all()
    for task in family.tasks("test"):
        x, y = task.params["target"]
        assert math.hypot(x, y) == pytest.approx(0.15) and math.atan2(y, x) % (2 * math.pi) == pytest.approx(
            task.params["angle"])


def test_families_are_deterministic_given_a_seed():
    for name in ("dmc/cheetah_vel", "dmc/reacher_goal"):
        assert make_family(name, seed=1).tasks("train") == make_family(name, seed=1).tasks("train")
        assert make_family(name, seed=1).tasks("train") != make_family(name, seed=2).tasks("train")
    family = make_family("gridworld/7")

    def draws(seed):
        rng = np.random.default_rng(seed)
        return [family.sample("train", rng).id for _ in range(20)]

    assert draws(0) == draws(0) and draws(0) != draws(1)


def test_metaworld_benchmarks():
    ml1 = make_family("metaworld/ml1-pick-place", seed=7)
    assert len(ml1.tasks("train")) == len(ml1.tasks("test")) == 50
    assert {t.params["env_name"] for t in ml1.tasks("test")} == {"pick-place-v3"}
    assert ml1.tasks("train")[3].params == {"benchmark": "ML1", "split": "train", "env_name": "pick-place-v3",
                                            "variation": 3, "seed": 7}
    ml10 = make_family("metaworld/ml10")
    train_envs = {t.params["env_name"] for t in ml10.tasks("train")}
    test_envs = {t.params["env_name"] for t in ml10.tasks("test")}
    assert (len(train_envs), len(test_envs)) == (10, 5) and not train_envs & test_envs
    import metaworld.env_dict as env_dict

    assert list(env_dict.ML10_V3["train"]) == [f"{n}-v3" for n in ML10_TRAIN]
    assert list(env_dict.ML10_V3["test"]) == [f"{n}-v3" for n in ML10_TEST]
    with pytest.raises(ValueError, match="unknown Meta-World task"):
        make_family("metaworld/ml1-pick-plaice")


def test_oracle_pool_is_train_then_test_with_distinct_ids():
    family = make_family("gridworld/5")
    train, test, oracle = family.tasks("train"), family.tasks("test"), family.tasks("oracle")
    assert [t.id for t in oracle] == list(range(14 + 7))
    assert [t.params for t in oracle] == [t.params for t in train + test]
    assert [t.split for t in oracle] == ["train"] * 14 + ["test"] * 7
    assert [t.id for t in family.tasks("test")] == list(range(7))  # the test split itself is unchanged
    rng = np.random.default_rng(0)
    assert {family.sample("oracle", rng).id for _ in range(200)} == set(range(21))


def test_unknown_family_and_split():
    with pytest.raises(ValueError, match="unknown task family"):
        make_family("dmc/walker_run")
    with pytest.raises(ValueError, match="unknown split"):
        make_family("gridworld/7").tasks("val")
