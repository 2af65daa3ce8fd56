"""The offline dataset: its layout on disk (`layout`), the writer the expert stage streams
episodes into (`writer`), the readers that load it flat onto the host or the device
(`reader`), and the transition table the offline learners train on (`transitions`)."""

from dockjax.data.layout import DATA_DIR, METADATA_FILE, PARTIAL_FILE, STATS_FILE, DatasetError
from dockjax.data.reader import (
    DeviceTable,
    load_transitions,
    load_transitions_to_device,
    normalizer_of,
    read_metadata,
    read_normalizer,
    read_stats,
)
from dockjax.data.transitions import Transitions
from dockjax.data.writer import DEFAULT_DATASET_ID, DatasetWriter, write_minari

__all__ = [
    "DATA_DIR", "DEFAULT_DATASET_ID", "METADATA_FILE", "PARTIAL_FILE",
    "STATS_FILE", "DatasetError", "DatasetWriter", "DeviceTable", "Transitions", "load_transitions",
    "load_transitions_to_device", "normalizer_of", "read_metadata", "read_normalizer", "read_stats",
    "write_minari",
]
