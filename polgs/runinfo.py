"""The run folder's four jobs under their old names, for the commands' callers (polgs/cli.py, polgs/bench.py).

Each job has its own module; import from there in new code:
- polgs/fingerprint.py: what a run was fitted on (`fingerprint_views`, `fingerprint_dataset`, `differences`);
- polgs/runrecord.py: run/run.json (`write_run_record`, `render_hashes`, `read_run_record`, `check_run_against`);
- polgs/checkpoint.py: run/checkpoint.npz (`pack_checkpoint`, `open_checkpoint`, `checkpoint_states`,
  `checkpoint_meta`, `trim_log`; `CheckpointError`);
- polgs/runfolder.py: output-folder preparation (`prepare_output`; `RunError`).
"""

from __future__ import annotations

from .checkpoint import (CHECKPOINT_VERSION, CheckpointError, checkpoint_meta, checkpoint_states,  # noqa: F401
                         open_checkpoint, pack_checkpoint, trim_log)
from .fingerprint import differences, fingerprint_arrays, fingerprint_dataset, fingerprint_views, gt_digests  # noqa: F401
from .runfolder import RunError, prepare_output  # noqa: F401
from .runrecord import RUN_FILE, RUN_FORMAT, RUN_VERSION, check_run_against, read_run_record, render_hashes  # noqa: F401
from .runrecord import write_run_record  # noqa: F401
