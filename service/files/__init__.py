"""File I/O at the edge of the pure layers: instrument files, user pupils, overrides, camera frames."""

from .frame_files import (
    CameraFrame,
    FrameFileError,
    IterationRun,
    LoopFile,
    read_command_table,
    read_frames,
    read_iteration_run,
    read_loop_record,
)
from .instrument_files import (
    apply_overrides,
    instrument_from_spec,
    load_instrument_config,
    load_instrument_file,
    read_pupil_file,
    resolve_instrument_config,
)

__all__ = ["CameraFrame", "FrameFileError", "IterationRun", "LoopFile", "read_command_table", "read_frames", "read_iteration_run",
           "read_loop_record", "apply_overrides", "instrument_from_spec", "load_instrument_config",
           "load_instrument_file", "read_pupil_file", "resolve_instrument_config"]
