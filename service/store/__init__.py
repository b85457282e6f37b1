"""The SQL replay store, split along its seams; this package re-exports what callers use.

- `recording`: one committed row per real step (read-backs and commanded settings), audit;
- `transitions`: rows to `agents.data.Transitions` arrays and back (one query, one bulk insert);
- `formats`: FERMI pickles, .npz and CSV, checked before they are decoded;
- `datasets`, `policies`: create, read, list, delete; the active policy per machine.
"""

from service.store.audit import audit_event
from service.store.codec import F64, pack, unpack
from service.store.datasets import (
    DatasetInUse,
    create_dataset,
    dataset_named,
    dataset_width,
    delete_dataset,
    get_dataset,
    list_datasets,
)
from service.store.formats import (
    FORMATS,
    NPZ_KEYS,
    check_width,
    csv_header,
    detect_format,
    from_csv,
    from_npz,
    read_buffer,
    to_csv,
    to_npz,
)
from service.store.policies import (
    VERIFIED_EPISODES,
    Verification,
    activate_policy,
    active_policy,
    get_policy,
    latest_checkpoint,
    list_policies,
    save_policy,
    verification,
    verifications,
)
from service.store.recording import AuditListener, Recorder, RunCancelled
from service.store.transitions import insert_transitions, load_transitions

__all__ = [
    "F64",
    "FORMATS",
    "NPZ_KEYS",
    "VERIFIED_EPISODES",
    "AuditListener",
    "DatasetInUse",
    "Recorder",
    "RunCancelled",
    "Verification",
    "activate_policy",
    "active_policy",
    "audit_event",
    "check_width",
    "create_dataset",
    "csv_header",
    "dataset_named",
    "dataset_width",
    "delete_dataset",
    "detect_format",
    "from_csv",
    "from_npz",
    "get_dataset",
    "get_policy",
    "insert_transitions",
    "latest_checkpoint",
    "list_datasets",
    "list_policies",
    "load_transitions",
    "pack",
    "read_buffer",
    "save_policy",
    "to_csv",
    "to_npz",
    "unpack",
    "verification",
    "verifications",
]
