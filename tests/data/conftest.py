"""The data tests' shared dataset: one small synthetic trajectory written once a module."""

import shutil

import numpy as np
import pytest

from dockjax import data
from tests.data.synthetic import DATASET_ID, SEEDS, make_traj


@pytest.fixture(scope="module")
def traj():
    return make_traj(np.random.default_rng(0))


@pytest.fixture(scope="module")
def written(traj, tmp_path_factory):
    """The test dataset where minari.load_dataset(DATASET_ID) looks under MINARI_DATASETS_PATH."""
    root = tmp_path_factory.mktemp("minari")
    path = root / DATASET_ID
    data.write_minari(path, traj, SEEDS, dataset_id=DATASET_ID, env_config={"noise": True, "dt": 0.01})
    return root, path


@pytest.fixture
def copy(written, tmp_path):
    """A private copy to corrupt."""
    dst = tmp_path / "ds"
    shutil.copytree(written[1], dst)
    return dst


