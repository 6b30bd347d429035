import numpy as np
import pytest

from hetero_il_ros.core.dataset import FleetDataset, GroundTruth
from hetero_il_ros.core.errors import FleetError


def demo(n=10, ds=3, da=2, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, ds)).astype(np.float32), rng.normal(size=(n, da)).astype(np.float32)


def test_fewer_than_two_demonstrators_is_refused():
    with pytest.raises(FleetError, match="at least 2 demonstrators.*got 1"):
        FleetDataset.from_arrays({"alice": demo()})


def test_empty_demonstrator_is_named():
    s, a = demo()
    with pytest.raises(FleetError, match="'bob' has no samples"):
        FleetDataset.from_arrays({"alice": (s, a), "bob": (s[:0], a[:0])})


def test_dimension_mismatch_names_the_demonstrator():
    with pytest.raises(FleetError, match=r"'bob' has state/action dims 4/2, but 'alice' has 3/2"):
        FleetDataset.from_arrays({"alice": demo(), "bob": demo(ds=4)})


def test_state_action_count_mismatch():
    s, a = demo()
    with pytest.raises(FleetError, match="'alice': 10 states but 9 actions"):
        FleetDataset.from_arrays({"alice": (s, a[:9]), "bob": demo()})


def test_nonfinite_rows_are_dropped_counted_and_the_rest_kept_unchanged():
    s, a = demo(n=10)
    s_bad, a_bad = s.copy(), a.copy()
    s_bad[2, 1] = np.nan
    a_bad[7, 0] = np.inf
    ds = FleetDataset.from_arrays({"alice": (s_bad, a_bad), "bob": demo(seed=1)})
    assert ds.dropped == {"alice": 2, "bob": 0}
    alice = ds.demonstrations[0]
    keep = [i for i in range(10) if i not in (2, 7)]
    np.testing.assert_array_equal(alice.states, s[keep])
    np.testing.assert_array_equal(alice.actions, a[keep])
    np.testing.assert_array_equal(alice.source_index, keep)
    # ground truth follows the kept rows, so evaluation never misaligns labels
    labels = np.arange(10) % 2 == 0
    truth = GroundTruth({"alice": labels, "bob": np.ones(10, bool)})
    np.testing.assert_array_equal(truth.aligned(ds)[0], labels[keep])


def test_all_nonfinite_demonstrator_is_refused():
    s, a = demo()
    s[:] = np.nan
    with pytest.raises(FleetError, match="'alice': all 10 samples contain NaN"):
        FleetDataset.from_arrays({"alice": (s, a), "bob": demo()})


def test_features_concatenate_in_demonstrator_order():
    ds = FleetDataset.from_arrays({"a": demo(n=3), "b": demo(n=5, seed=2)})
    x, z = ds.features()
    assert x.shape == (8, 5) and x.dtype == np.float32
    np.testing.assert_array_equal(z, [0, 0, 0, 1, 1, 1, 1, 1])
    np.testing.assert_array_equal(ds.offsets(), [0, 3, 8])


def test_episodes_follow_the_kept_rows_and_enter_the_digest():
    s, a = demo(n=6)
    s[1, 0] = np.nan
    episodes = {"alice": np.array([0, 0, 1, 1, 2, 2]), "bob": np.zeros(10, int)}
    ds = FleetDataset.from_arrays({"alice": (s, a), "bob": demo(seed=1)}, episodes=episodes)
    assert ds.has_episodes
    np.testing.assert_array_equal(ds.demonstrations[0].episodes, [0, 1, 1, 2, 2])
    without = FleetDataset.from_arrays({"alice": (s, a), "bob": demo(seed=1)})
    assert not without.has_episodes and without.digest() != ds.digest()
    shifted = {**episodes, "bob": np.ones(10, int)}
    assert FleetDataset.from_arrays({"alice": (s, a), "bob": demo(seed=1)}, episodes=shifted).digest() != ds.digest()
    # steps too: they say which rows are Stage 2's transitions, so a renumbering is another fleet
    steps = {"alice": np.array([0, 1, 0, 1, 0, 1]), "bob": np.arange(10)}
    with_steps = FleetDataset.from_arrays({"alice": (s, a), "bob": demo(seed=1)}, episodes=episodes, steps=steps)
    other_steps = {**steps, "bob": np.arange(10) * 2}
    renumbered = FleetDataset.from_arrays({"alice": (s, a), "bob": demo(seed=1)}, episodes=episodes, steps=other_steps)
    assert len({ds.digest(), with_steps.digest(), renumbered.digest()}) == 3


def test_episode_numbers_of_the_wrong_length_or_for_some_demonstrators_only_are_refused():
    with pytest.raises(FleetError, match=r"'alice': \(9,\) episode numbers for 10 samples"):
        FleetDataset.from_arrays({"alice": demo(), "bob": demo()}, episodes={"alice": np.zeros(9), "bob": np.zeros(10)})
    with pytest.raises(FleetError, match=r"every demonstrator or none.*\['bob'\]"):
        FleetDataset.from_arrays({"alice": demo(), "bob": demo()}, episodes={"alice": np.zeros(10)})
