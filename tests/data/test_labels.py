import numpy as np

from eprecon.data.labels import (
    NUM_CLASSES,
    SCANNET20_IDS,
    STUFF_IDS,
    THING_IDS,
    class_colors,
    nyu40_name,
    nyu40_to_train,
    train_to_nyu40,
)


def test_vocabulary():
    assert NUM_CLASSES == 20 and len(THING_IDS) == 18 and STUFF_IDS == (1, 2)
    assert SCANNET20_IDS == (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36, 39)
    assert nyu40_name(33) == "toilet" and nyu40_name(22) == "ceiling"
    assert nyu40_name(13) == "nyu40:13"


def test_train_id_round_trip():
    ids = np.array(SCANNET20_IDS)
    np.testing.assert_array_equal(nyu40_to_train(ids), np.arange(20))
    np.testing.assert_array_equal(train_to_nyu40(nyu40_to_train(ids)), ids)
    # Non-benchmark and out-of-range ids are ignored, not wrapped.
    assert nyu40_to_train(np.array([0, 13, 22, 40, 300, -1])).tolist() == [255] * 6
    assert train_to_nyu40(np.array([255, -1, 20])).tolist() == [0, 0, 0]


def test_colors_distinct():
    colors = class_colors()
    assert set(SCANNET20_IDS) <= set(colors)
    assert len(set(colors.values())) == len(colors)


def test_data_error_pickles():
    import pickle

    from eprecon.data.frames import DataError

    err = pickle.loads(pickle.dumps(DataError("poses.txt", "pose is not rigid", line=7)))
    assert isinstance(err, DataError) and str(err) == "poses.txt:7: pose is not rigid"
