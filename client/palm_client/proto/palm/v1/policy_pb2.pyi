from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class ImageEncoding(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    IMAGE_ENCODING_UNSPECIFIED: _ClassVar[ImageEncoding]
    RAW: _ClassVar[ImageEncoding]
    JPEG: _ClassVar[ImageEncoding]
    PNG: _ClassVar[ImageEncoding]
IMAGE_ENCODING_UNSPECIFIED: ImageEncoding
RAW: ImageEncoding
JPEG: ImageEncoding
PNG: ImageEncoding

class Tensor(_message.Message):
    __slots__ = ("dtype", "shape", "data")
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    dtype: str
    shape: _containers.RepeatedScalarFieldContainer[int]
    data: bytes
    def __init__(self, dtype: _Optional[str] = ..., shape: _Optional[_Iterable[int]] = ..., data: _Optional[bytes] = ...) -> None: ...

class Image(_message.Message):
    __slots__ = ("camera", "encoding", "height", "width", "channels", "dtype", "data")
    CAMERA_FIELD_NUMBER: _ClassVar[int]
    ENCODING_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    CHANNELS_FIELD_NUMBER: _ClassVar[int]
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    camera: str
    encoding: ImageEncoding
    height: int
    width: int
    channels: int
    dtype: str
    data: bytes
    def __init__(self, camera: _Optional[str] = ..., encoding: _Optional[_Union[ImageEncoding, str]] = ..., height: _Optional[int] = ..., width: _Optional[int] = ..., channels: _Optional[int] = ..., dtype: _Optional[str] = ..., data: _Optional[bytes] = ...) -> None: ...

class Observation(_message.Message):
    __slots__ = ("images", "state")
    IMAGES_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    images: _containers.RepeatedCompositeFieldContainer[Image]
    state: Tensor
    def __init__(self, images: _Optional[_Iterable[_Union[Image, _Mapping]]] = ..., state: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...

class CameraSpec(_message.Message):
    __slots__ = ("name", "height", "width", "channels")
    NAME_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    CHANNELS_FIELD_NUMBER: _ClassVar[int]
    name: str
    height: int
    width: int
    channels: int
    def __init__(self, name: _Optional[str] = ..., height: _Optional[int] = ..., width: _Optional[int] = ..., channels: _Optional[int] = ...) -> None: ...

class GetMetadataRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class Metadata(_message.Message):
    __slots__ = ("protocol_version", "server_version", "model_name", "preset", "checkpoint_hash", "cameras", "image_encodings", "state_names", "action_names", "state_dim", "action_dim", "chunk", "history", "control_hz", "progress_threshold", "max_stages", "max_batch", "max_message_bytes", "max_instruction_chars", "min_subtask_steps", "history_stride", "state_min", "state_max", "progress_confirm_acts", "replica_id", "done_confirm_acts", "stall_acts", "stall_noise_scale", "instruction_mode")
    PROTOCOL_VERSION_FIELD_NUMBER: _ClassVar[int]
    SERVER_VERSION_FIELD_NUMBER: _ClassVar[int]
    MODEL_NAME_FIELD_NUMBER: _ClassVar[int]
    PRESET_FIELD_NUMBER: _ClassVar[int]
    CHECKPOINT_HASH_FIELD_NUMBER: _ClassVar[int]
    CAMERAS_FIELD_NUMBER: _ClassVar[int]
    IMAGE_ENCODINGS_FIELD_NUMBER: _ClassVar[int]
    STATE_NAMES_FIELD_NUMBER: _ClassVar[int]
    ACTION_NAMES_FIELD_NUMBER: _ClassVar[int]
    STATE_DIM_FIELD_NUMBER: _ClassVar[int]
    ACTION_DIM_FIELD_NUMBER: _ClassVar[int]
    CHUNK_FIELD_NUMBER: _ClassVar[int]
    HISTORY_FIELD_NUMBER: _ClassVar[int]
    CONTROL_HZ_FIELD_NUMBER: _ClassVar[int]
    PROGRESS_THRESHOLD_FIELD_NUMBER: _ClassVar[int]
    MAX_STAGES_FIELD_NUMBER: _ClassVar[int]
    MAX_BATCH_FIELD_NUMBER: _ClassVar[int]
    MAX_MESSAGE_BYTES_FIELD_NUMBER: _ClassVar[int]
    MAX_INSTRUCTION_CHARS_FIELD_NUMBER: _ClassVar[int]
    MIN_SUBTASK_STEPS_FIELD_NUMBER: _ClassVar[int]
    HISTORY_STRIDE_FIELD_NUMBER: _ClassVar[int]
    STATE_MIN_FIELD_NUMBER: _ClassVar[int]
    STATE_MAX_FIELD_NUMBER: _ClassVar[int]
    PROGRESS_CONFIRM_ACTS_FIELD_NUMBER: _ClassVar[int]
    REPLICA_ID_FIELD_NUMBER: _ClassVar[int]
    DONE_CONFIRM_ACTS_FIELD_NUMBER: _ClassVar[int]
    STALL_ACTS_FIELD_NUMBER: _ClassVar[int]
    STALL_NOISE_SCALE_FIELD_NUMBER: _ClassVar[int]
    INSTRUCTION_MODE_FIELD_NUMBER: _ClassVar[int]
    protocol_version: str
    server_version: str
    model_name: str
    preset: str
    checkpoint_hash: str
    cameras: _containers.RepeatedCompositeFieldContainer[CameraSpec]
    image_encodings: _containers.RepeatedScalarFieldContainer[ImageEncoding]
    state_names: _containers.RepeatedScalarFieldContainer[str]
    action_names: _containers.RepeatedScalarFieldContainer[str]
    state_dim: int
    action_dim: int
    chunk: int
    history: int
    control_hz: float
    progress_threshold: float
    max_stages: int
    max_batch: int
    max_message_bytes: int
    max_instruction_chars: int
    min_subtask_steps: int
    history_stride: int
    state_min: _containers.RepeatedScalarFieldContainer[float]
    state_max: _containers.RepeatedScalarFieldContainer[float]
    progress_confirm_acts: int
    replica_id: str
    done_confirm_acts: int
    stall_acts: int
    stall_noise_scale: float
    instruction_mode: str
    def __init__(self, protocol_version: _Optional[str] = ..., server_version: _Optional[str] = ..., model_name: _Optional[str] = ..., preset: _Optional[str] = ..., checkpoint_hash: _Optional[str] = ..., cameras: _Optional[_Iterable[_Union[CameraSpec, _Mapping]]] = ..., image_encodings: _Optional[_Iterable[_Union[ImageEncoding, str]]] = ..., state_names: _Optional[_Iterable[str]] = ..., action_names: _Optional[_Iterable[str]] = ..., state_dim: _Optional[int] = ..., action_dim: _Optional[int] = ..., chunk: _Optional[int] = ..., history: _Optional[int] = ..., control_hz: _Optional[float] = ..., progress_threshold: _Optional[float] = ..., max_stages: _Optional[int] = ..., max_batch: _Optional[int] = ..., max_message_bytes: _Optional[int] = ..., max_instruction_chars: _Optional[int] = ..., min_subtask_steps: _Optional[int] = ..., history_stride: _Optional[int] = ..., state_min: _Optional[_Iterable[float]] = ..., state_max: _Optional[_Iterable[float]] = ..., progress_confirm_acts: _Optional[int] = ..., replica_id: _Optional[str] = ..., done_confirm_acts: _Optional[int] = ..., stall_acts: _Optional[int] = ..., stall_noise_scale: _Optional[float] = ..., instruction_mode: _Optional[str] = ...) -> None: ...

class ResetRequest(_message.Message):
    __slots__ = ("instruction", "subtasks", "episode_id", "seed", "num_subtasks")
    INSTRUCTION_FIELD_NUMBER: _ClassVar[int]
    SUBTASKS_FIELD_NUMBER: _ClassVar[int]
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    NUM_SUBTASKS_FIELD_NUMBER: _ClassVar[int]
    instruction: str
    subtasks: _containers.RepeatedScalarFieldContainer[str]
    episode_id: str
    seed: int
    num_subtasks: int
    def __init__(self, instruction: _Optional[str] = ..., subtasks: _Optional[_Iterable[str]] = ..., episode_id: _Optional[str] = ..., seed: _Optional[int] = ..., num_subtasks: _Optional[int] = ...) -> None: ...

class ResetResponse(_message.Message):
    __slots__ = ("episode_id", "seed", "subtask_count", "subtask_instruction", "metadata", "replica_id")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    SUBTASK_COUNT_FIELD_NUMBER: _ClassVar[int]
    SUBTASK_INSTRUCTION_FIELD_NUMBER: _ClassVar[int]
    METADATA_FIELD_NUMBER: _ClassVar[int]
    REPLICA_ID_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    seed: int
    subtask_count: int
    subtask_instruction: str
    metadata: Metadata
    replica_id: str
    def __init__(self, episode_id: _Optional[str] = ..., seed: _Optional[int] = ..., subtask_count: _Optional[int] = ..., subtask_instruction: _Optional[str] = ..., metadata: _Optional[_Union[Metadata, _Mapping]] = ..., replica_id: _Optional[str] = ...) -> None: ...

class ActRequest(_message.Message):
    __slots__ = ("episode_id", "seq", "observation", "deadline_ms")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    DEADLINE_MS_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    seq: int
    observation: Observation
    deadline_ms: int
    def __init__(self, episode_id: _Optional[str] = ..., seq: _Optional[int] = ..., observation: _Optional[_Union[Observation, _Mapping]] = ..., deadline_ms: _Optional[int] = ...) -> None: ...

class StageTimings(_message.Message):
    __slots__ = ("queue_ms", "decode_ms", "encode_ms", "backbone_ms", "sampling_ms", "total_ms", "batch_size")
    QUEUE_MS_FIELD_NUMBER: _ClassVar[int]
    DECODE_MS_FIELD_NUMBER: _ClassVar[int]
    ENCODE_MS_FIELD_NUMBER: _ClassVar[int]
    BACKBONE_MS_FIELD_NUMBER: _ClassVar[int]
    SAMPLING_MS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_MS_FIELD_NUMBER: _ClassVar[int]
    BATCH_SIZE_FIELD_NUMBER: _ClassVar[int]
    queue_ms: float
    decode_ms: float
    encode_ms: float
    backbone_ms: float
    sampling_ms: float
    total_ms: float
    batch_size: int
    def __init__(self, queue_ms: _Optional[float] = ..., decode_ms: _Optional[float] = ..., encode_ms: _Optional[float] = ..., backbone_ms: _Optional[float] = ..., sampling_ms: _Optional[float] = ..., total_ms: _Optional[float] = ..., batch_size: _Optional[int] = ...) -> None: ...

class ActResponse(_message.Message):
    __slots__ = ("episode_id", "seq", "actions", "progress", "stage", "subtask_index", "subtask_count", "subtask_instruction", "subtask_done", "episode_done", "timings")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    PROGRESS_FIELD_NUMBER: _ClassVar[int]
    STAGE_FIELD_NUMBER: _ClassVar[int]
    SUBTASK_INDEX_FIELD_NUMBER: _ClassVar[int]
    SUBTASK_COUNT_FIELD_NUMBER: _ClassVar[int]
    SUBTASK_INSTRUCTION_FIELD_NUMBER: _ClassVar[int]
    SUBTASK_DONE_FIELD_NUMBER: _ClassVar[int]
    EPISODE_DONE_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    seq: int
    actions: Tensor
    progress: Tensor
    stage: int
    subtask_index: int
    subtask_count: int
    subtask_instruction: str
    subtask_done: bool
    episode_done: bool
    timings: StageTimings
    def __init__(self, episode_id: _Optional[str] = ..., seq: _Optional[int] = ..., actions: _Optional[_Union[Tensor, _Mapping]] = ..., progress: _Optional[_Union[Tensor, _Mapping]] = ..., stage: _Optional[int] = ..., subtask_index: _Optional[int] = ..., subtask_count: _Optional[int] = ..., subtask_instruction: _Optional[str] = ..., subtask_done: _Optional[bool] = ..., episode_done: _Optional[bool] = ..., timings: _Optional[_Union[StageTimings, _Mapping]] = ...) -> None: ...

class EndEpisodeRequest(_message.Message):
    __slots__ = ("episode_id",)
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    def __init__(self, episode_id: _Optional[str] = ...) -> None: ...

class EndEpisodeResponse(_message.Message):
    __slots__ = ("episode_id", "steps")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    steps: int
    def __init__(self, episode_id: _Optional[str] = ..., steps: _Optional[int] = ...) -> None: ...

class GetLoadRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class LoadReport(_message.Message):
    __slots__ = ("replica_id", "open_episodes", "max_episodes", "queue_depth", "draining", "serving")
    REPLICA_ID_FIELD_NUMBER: _ClassVar[int]
    OPEN_EPISODES_FIELD_NUMBER: _ClassVar[int]
    MAX_EPISODES_FIELD_NUMBER: _ClassVar[int]
    QUEUE_DEPTH_FIELD_NUMBER: _ClassVar[int]
    DRAINING_FIELD_NUMBER: _ClassVar[int]
    SERVING_FIELD_NUMBER: _ClassVar[int]
    replica_id: str
    open_episodes: int
    max_episodes: int
    queue_depth: int
    draining: bool
    serving: bool
    def __init__(self, replica_id: _Optional[str] = ..., open_episodes: _Optional[int] = ..., max_episodes: _Optional[int] = ..., queue_depth: _Optional[int] = ..., draining: _Optional[bool] = ..., serving: _Optional[bool] = ...) -> None: ...

class ExportEpisodeRequest(_message.Message):
    __slots__ = ("episode_id", "close")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    CLOSE_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    close: bool
    def __init__(self, episode_id: _Optional[str] = ..., close: _Optional[bool] = ...) -> None: ...

class SubtaskTrackerState(_message.Message):
    __slots__ = ("count", "threshold", "min_steps", "instructions", "index", "steps_in_subtask", "confirm_acts", "acts_above", "done_confirm_acts")
    COUNT_FIELD_NUMBER: _ClassVar[int]
    THRESHOLD_FIELD_NUMBER: _ClassVar[int]
    MIN_STEPS_FIELD_NUMBER: _ClassVar[int]
    INSTRUCTIONS_FIELD_NUMBER: _ClassVar[int]
    INDEX_FIELD_NUMBER: _ClassVar[int]
    STEPS_IN_SUBTASK_FIELD_NUMBER: _ClassVar[int]
    CONFIRM_ACTS_FIELD_NUMBER: _ClassVar[int]
    ACTS_ABOVE_FIELD_NUMBER: _ClassVar[int]
    DONE_CONFIRM_ACTS_FIELD_NUMBER: _ClassVar[int]
    count: int
    threshold: float
    min_steps: int
    instructions: _containers.RepeatedScalarFieldContainer[str]
    index: int
    steps_in_subtask: int
    confirm_acts: int
    acts_above: int
    done_confirm_acts: int
    def __init__(self, count: _Optional[int] = ..., threshold: _Optional[float] = ..., min_steps: _Optional[int] = ..., instructions: _Optional[_Iterable[str]] = ..., index: _Optional[int] = ..., steps_in_subtask: _Optional[int] = ..., confirm_acts: _Optional[int] = ..., acts_above: _Optional[int] = ..., done_confirm_acts: _Optional[int] = ...) -> None: ...

class EpisodeExport(_message.Message):
    __slots__ = ("episode_id", "checkpoint_hash", "replica_id", "owner", "seed", "instruction", "policy_instruction", "step_index", "frames", "frames_dtype", "states", "tracker", "last_seq", "last_response", "steps", "step_instructions")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    CHECKPOINT_HASH_FIELD_NUMBER: _ClassVar[int]
    REPLICA_ID_FIELD_NUMBER: _ClassVar[int]
    OWNER_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    INSTRUCTION_FIELD_NUMBER: _ClassVar[int]
    POLICY_INSTRUCTION_FIELD_NUMBER: _ClassVar[int]
    STEP_INDEX_FIELD_NUMBER: _ClassVar[int]
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    FRAMES_DTYPE_FIELD_NUMBER: _ClassVar[int]
    STATES_FIELD_NUMBER: _ClassVar[int]
    TRACKER_FIELD_NUMBER: _ClassVar[int]
    LAST_SEQ_FIELD_NUMBER: _ClassVar[int]
    LAST_RESPONSE_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    STEP_INSTRUCTIONS_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    checkpoint_hash: str
    replica_id: str
    owner: str
    seed: int
    instruction: str
    policy_instruction: str
    step_index: int
    frames: Tensor
    frames_dtype: str
    states: Tensor
    tracker: SubtaskTrackerState
    last_seq: int
    last_response: ActResponse
    steps: int
    step_instructions: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, episode_id: _Optional[str] = ..., checkpoint_hash: _Optional[str] = ..., replica_id: _Optional[str] = ..., owner: _Optional[str] = ..., seed: _Optional[int] = ..., instruction: _Optional[str] = ..., policy_instruction: _Optional[str] = ..., step_index: _Optional[int] = ..., frames: _Optional[_Union[Tensor, _Mapping]] = ..., frames_dtype: _Optional[str] = ..., states: _Optional[_Union[Tensor, _Mapping]] = ..., tracker: _Optional[_Union[SubtaskTrackerState, _Mapping]] = ..., last_seq: _Optional[int] = ..., last_response: _Optional[_Union[ActResponse, _Mapping]] = ..., steps: _Optional[int] = ..., step_instructions: _Optional[_Iterable[str]] = ...) -> None: ...

class ImportEpisodeResponse(_message.Message):
    __slots__ = ("episode_id", "replica_id", "last_seq", "steps")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    REPLICA_ID_FIELD_NUMBER: _ClassVar[int]
    LAST_SEQ_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    replica_id: str
    last_seq: int
    steps: int
    def __init__(self, episode_id: _Optional[str] = ..., replica_id: _Optional[str] = ..., last_seq: _Optional[int] = ..., steps: _Optional[int] = ...) -> None: ...
