"""Score a grasp database in chunks, resumably, into an HDF5 results file (or a CSV).

The results file is created whole before the first chunk (every dataset allocated, filled
with NaN / -1) and flushed; each chunk's rows are then written and flushed, and only after
that is the chunk's flag in ``committed`` set and flushed. A run killed at any moment leaves a
readable file whose committed chunks are complete; ``resume=True`` scores only the chunks
not committed. A CSV output is written at the end, atomically (temporary file + rename),
from its checkpoint ``<out>.ckpt.h5``, which is then removed; so is a ``.parquet`` output
(needs pyarrow). An existing checkpoint, like an existing output, is refused without
``resume`` (continue it) or ``overwrite`` (start again).

A row whose grasp could not be scored (NONFINITE, INVALID) has no contact states and no
configuration counts, and an INFEASIBLE row (no feasible configuration) no states: 0 in the
HDF5 file, empty in a CSV or Parquet file (``NO_STATES``, ``NO_COUNTS``).

Several processes (``jax.distributed``, :func:`score_distributed`) each score a contiguous
block of the chunks (:func:`jaxgrasp.process_shard` of the chunks) into their own part file
``<out>.part-<I>-of-<N>.h5`` of the same layout, resumable the same way; :func:`merge` joins
the complete parts into ``out``. The chunks are those of one process scoring everything, so
every grasp is scored in the same batch as there, and the merged file holds the same rows and
values as a single-process run of the same options.
"""

from jaxgrasp.scoring._files import (
    METHODS, NO_COUNTS, NO_STATES, RESULT_FIELDS, MergeError, NotResultsError,
    OutputExistsError, ResumeError, ScoreInterrupted, checkpoint_path, has_counts, has_states,
    part_path, read_results,
)
from jaxgrasp.scoring._parts import merge, score_distributed, score_part
from jaxgrasp.scoring._run import check_output, chunk_for, score

__all__ = [
    "METHODS", "NO_COUNTS", "NO_STATES", "RESULT_FIELDS", "MergeError", "NotResultsError",
    "OutputExistsError", "ResumeError", "ScoreInterrupted", "check_output", "checkpoint_path",
    "chunk_for", "has_counts", "has_states", "merge", "part_path", "read_results", "score",
    "score_distributed", "score_part",
]
