"""dockjax.data.layout: how the arrays lie in the files, and reading another writer's layout."""


import h5py
import jax
import numpy as np

from dockjax import data


def test_every_array_is_one_deflated_chunk(written):
    """Ordinary shuffle + deflate datasets (any HDF5 reader undoes them), each one chunk."""
    with h5py.File(written[1] / "data" / "main_data.hdf5", "r") as f:
        ep = f["episode_0"]
        for d in (ep["observations/noisy"], ep["actions"], ep["infos/contact_wrench"], ep["infos/success"]):
            assert d.compression == "gzip" and d.shuffle and not d.fletcher32, d.name
            assert d.chunks == d.shape, d.name


def test_arrays_laid_out_by_another_writer_read_the_same(written, copy):
    """Datasets not laid out as the writer lays them out (other filters, several chunks,
    contiguous) are read through HDF5's own filters: the same values, the digests still hold."""
    with h5py.File(copy / "data" / "main_data.hdf5", "r+") as f:
        for key, layout in [("episode_0/actions", dict(compression="lzf")),
                            ("episode_1/observations/noisy", dict(chunks=(2, 42), compression="gzip",
                                                                  shuffle=True)),
                            ("episode_2/rewards", {})]:
            values = f[key][()]
            del f[key]
            f.create_dataset(key, data=values, **layout)
    want, _, _ = data.load_transitions(written[1])
    got, _, _ = data.load_transitions(copy)
    for a, b in zip(jax.tree.leaves(want), jax.tree.leaves(got), strict=True):
        np.testing.assert_array_equal(a, b)


