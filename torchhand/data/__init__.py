"""Files and datasets: sequence, result and label files (HDF5), and the ``Dataset`` s over them.

- :mod:`torchhand.data.sequence`: :class:`SequenceData` and the sequence file (:func:`write_sequence`,
  :func:`read_sequence`, :func:`read_sequence_frame`).
- :mod:`torchhand.data.result`: the result file of one tracked sequence (:func:`write_result`, :func:`read_result`).
- :mod:`torchhand.data.labels`: label shards of synthetic training samples (:func:`write_label_shard`,
  :func:`read_label_shard`).
- :mod:`torchhand.data.dataset`: :class:`SequenceDataset` (frames of many files), :class:`LabelDataset` (samples of
  many shards) and :func:`collate_padded`.
- :mod:`torchhand.data.hdf5`: the checks, safe reads and atomic writes the file formats share.

The names are imported lazily, so ``import torchhand.data`` does not import h5py until one is used.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from torchhand.lazy import lazy_exports

_LAZY = {
    "FORMAT_VERSION": "torchhand.data.hdf5",
    "SEQUENCE_FORMAT": "torchhand.data.sequence",
    "SequenceData": "torchhand.data.sequence",
    "write_sequence": "torchhand.data.sequence",
    "read_sequence": "torchhand.data.sequence",
    "read_sequence_frame": "torchhand.data.sequence",
    "RESULT_FORMAT": "torchhand.data.result",
    "write_result": "torchhand.data.result",
    "read_result": "torchhand.data.result",
    "LABEL_FORMAT": "torchhand.data.labels",
    "write_label_shard": "torchhand.data.labels",
    "read_label_shard": "torchhand.data.labels",
    "SequenceDataset": "torchhand.data.dataset",
    "LabelDataset": "torchhand.data.dataset",
    "collate_padded": "torchhand.data.dataset",
}
__getattr__, __dir__ = lazy_exports(__name__, _LAZY)

if TYPE_CHECKING:
    from torchhand.data.dataset import LabelDataset, SequenceDataset, collate_padded
    from torchhand.data.hdf5 import FORMAT_VERSION
    from torchhand.data.labels import LABEL_FORMAT, read_label_shard, write_label_shard
    from torchhand.data.result import RESULT_FORMAT, read_result, write_result
    from torchhand.data.sequence import (
        SEQUENCE_FORMAT,
        SequenceData,
        read_sequence,
        read_sequence_frame,
        write_sequence,
    )

__all__ = list(_LAZY)
