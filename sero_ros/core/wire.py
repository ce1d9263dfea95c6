"""The wire format between a policy node and a learner node (``learner: remote``), ROS-free.

Standard messages only, so any ROS 2 tool can record and replay them (docs/DESIGN.md, "The
learner over DDS"):

- A **transition** is one flat float64 array (std_msgs/Float64MultiArray ``data``)::

      [version, obs_size, action_size, sequence,
       obs (obs_size), action (action_size), next_obs (obs_size),
       task_reward, terminated, in_distribution, uncertainty, next_uncertainty]

  ``sequence`` counts the sender's transitions from 1 (float64 holds integers exactly up to
  2^53); the learner acknowledges the last one it took. The layout's one dimension is
  labelled ``sero_transition/<version>/<task>``, so another robot's stream is refused by name
  even where the sizes agree.
- **Weights** are a safetensors payload (std_msgs/UInt8MultiArray ``data``) of the acting
  policy's tensors, whose metadata says what they are for: format, task, sizes, the policy
  version (publications so far) and the learner's update count.

Decoding checks everything (version, task, sizes, finite values, tensor names and shapes)
and raises ``WireError`` naming the first problem; nothing half-decoded gets out.
"""
from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load, save

from .networks import GaussianPolicy

TRANSITION_VERSION = 1
WEIGHTS_FORMAT = "sero_policy_weights/1"
_TRANSITION_HEADER = 4   # version, obs_size, action_size, sequence
_TRANSITION_TAIL = 5     # task_reward, terminated, in_distribution, uncertainty, next_uncertainty
_METADATA_KEY = "sero_weights"
_ACTION_TOLERANCE = 1e-6
"""Of the action range: how far outside it an action may be and still count as in it."""


class WireError(ValueError):
    """A transition or a weights payload that is malformed or meant for something else."""

    def __init__(self, message: str, sequence: int | None = None):
        super().__init__(message)
        self.sequence = sequence
        """A refused transition's sequence number where it was readable (the task's layout, a
        positive integer): the learner acknowledges it, so that its sender waits for nothing."""


def transition_label(task: str) -> str:
    """The label of a transition array's dimension: the format's version and the robot task."""
    return f"sero_transition/{TRANSITION_VERSION}/{task}"


def transition_length(obs_size: int, action_size: int) -> int:
    return _TRANSITION_HEADER + 2 * obs_size + action_size + _TRANSITION_TAIL


@dataclass(frozen=True)
class Transition:
    """One decoded transition, in the shapes ``ReplayBuffer.add`` takes."""

    sequence: int
    obs: np.ndarray
    action: np.ndarray
    next_obs: np.ndarray
    task_reward: float
    terminated: bool
    in_distribution: bool
    uncertainty: float
    next_uncertainty: float


def encode_transition(sequence: int, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray,
                      task_reward: float, terminated: bool, in_distribution: bool, uncertainty: float,
                      next_uncertainty: float) -> np.ndarray:
    """One transition as the flat float64 array of the module docstring (sizes from ``obs`` and
    ``action``); unchecked: ``decode_transition`` checks at the receiving end."""
    obs_size, action_size = len(obs), len(action)
    return np.concatenate((
        [TRANSITION_VERSION, obs_size, action_size, sequence], obs, action, next_obs,
        [task_reward, float(terminated), float(in_distribution), uncertainty, next_uncertainty],
    )).astype(np.float64)


def decode_transition(data: np.ndarray, label: str, task: str, obs_size: int, action_size: int, *,
                      action_low: np.ndarray, action_high: np.ndarray, value_bound: float = math.inf) -> Transition:
    """The transition in ``data`` (with its layout ``label``) for ``task``; WireError otherwise,
    also for a state, action or reward beyond ``value_bound`` (the task's state bound: finite
    in float32 but no physical step, and one such row makes every update that samples it
    overflow) and for an action outside [``action_low``, ``action_high``] (the policy's range,
    which its sender clips to: no such step happened)."""
    expected_label = transition_label(task)
    if label != expected_label:
        raise WireError(f"transition labelled {label!r}, expected {expected_label!r}")
    data = np.asarray(data, dtype=np.float64)
    if len(data) < _TRANSITION_HEADER:
        raise WireError(f"transition of {len(data)} values: shorter than its header")
    version, sent_obs, sent_action, sequence = data[:_TRANSITION_HEADER]
    if version != TRANSITION_VERSION:
        raise WireError(f"transition format version {version:g}, this node reads {TRANSITION_VERSION}")
    if (sent_obs, sent_action) != (obs_size, action_size):
        raise WireError(f"transition for obs {sent_obs:g} / action {sent_action:g} values, "
                        f"{task} has {obs_size} / {action_size}")
    expected = transition_length(obs_size, action_size)
    if len(data) != expected:
        raise WireError(f"transition of {len(data)} values, {task} needs {expected}")
    if not math.isfinite(sequence) or sequence < 1 or sequence != math.floor(sequence):
        raise WireError(f"transition sequence number {sequence:g} is not a positive integer")
    number = int(sequence)   # readable from here on: a refusal carries it, to be acknowledged
    if not np.isfinite(data).all():
        bad = int(np.flatnonzero(~np.isfinite(data))[0])
        raise WireError(f"transition {number} holds {data[bad]} at index {bad}", number)
    obs_end, action_end = _TRANSITION_HEADER + obs_size, _TRANSITION_HEADER + obs_size + action_size
    next_end = action_end + obs_size
    reward, terminated, in_distribution, uncertainty, next_uncertainty = data[next_end:]
    beyond = np.flatnonzero(np.abs(data[_TRANSITION_HEADER:next_end + 1]) > value_bound)
    if beyond.size:
        index = int(beyond[0]) + _TRANSITION_HEADER
        raise WireError(f"transition {number} holds {data[index]:g} at index {index}, beyond the bound "
                        f"{value_bound:g}", number)
    action = data[obs_end:action_end]
    low, high = np.asarray(action_low, dtype=np.float64), np.asarray(action_high, dtype=np.float64)
    slack = _ACTION_TOLERANCE * (high - low)   # rounding: the policy's bounds are float32
    outside = np.flatnonzero((action < low - slack) | (action > high + slack))
    if outside.size:
        i = int(outside[0])
        raise WireError(f"transition {number} holds action {action[i]:g} at index {obs_end + i} (action {i}), "
                        f"outside the action range [{low[i]:g}, {high[i]:g}]", number)
    for name, flag in (("terminated", terminated), ("in_distribution", in_distribution)):
        if flag not in (0.0, 1.0):
            raise WireError(f"transition {number}: {name} is {flag:g}, not 0 or 1", number)
    return Transition(number, data[_TRANSITION_HEADER:obs_end], action, data[action_end:next_end], float(reward),
                      bool(terminated), bool(in_distribution), float(uncertainty), float(next_uncertainty))


@dataclass(frozen=True)
class WeightsHeader:
    task: str
    obs_size: int
    action_size: int
    hidden_size: int
    policy_version: int
    """Publications of improved weights so far (the learner's count)."""
    updates: int
    """The learner's gradient updates behind these weights."""


def encode_weights(policy: GaussianPolicy, header: WeightsHeader) -> bytes:
    """The safetensors payload of ``policy``'s tensors, ``header`` in its metadata."""
    metadata = {"format": WEIGHTS_FORMAT, **header.__dict__}
    tensors = {name: tensor.detach().contiguous() for name, tensor in policy.state_dict().items()}
    return save(tensors, metadata={_METADATA_KEY: json.dumps(metadata)})


def decode_weights(payload: bytes, reference: GaussianPolicy,
                   task: str) -> tuple[dict[str, torch.Tensor], WeightsHeader]:
    """The tensors of ``payload`` checked against ``reference`` (same names and shapes) and
    ``task``, and their header; WireError naming the first problem otherwise."""
    try:
        tensors = load(bytes(payload))
    except (SafetensorError, ValueError, RuntimeError) as error:
        raise WireError(f"weights payload of {len(payload)} bytes is no safetensors data ({error})") from error
    header = _weights_header(payload)
    if header.task != task:
        raise WireError(f"weights for {header.task}, this policy is for {task}")
    sizes = (header.obs_size, header.action_size, header.hidden_size)
    expected_sizes = (reference.obs_size, reference.action_size, reference.hidden_size)
    if sizes != expected_sizes:
        raise WireError(f"weights for obs/action/hidden sizes {sizes}, this policy has {expected_sizes}")
    expected = reference.state_dict()
    if set(tensors) != set(expected):
        raise WireError(f"weights tensors {sorted(tensors)} do not match the policy's {sorted(expected)}")
    for name, tensor in tensors.items():
        if tensor.shape != expected[name].shape:
            raise WireError(f"weights tensor {name} has shape {tuple(tensor.shape)}, "
                            f"the policy needs {tuple(expected[name].shape)}")
        if tensor.dtype != expected[name].dtype:
            # Cast into the policy, a float64 1e300 would turn into inf.
            raise WireError(f"weights tensor {name} is {tensor.dtype}, the policy holds {expected[name].dtype}")
        if not bool(torch.isfinite(tensor).all()):
            raise WireError(f"weights tensor {name} holds non-finite values")
    return tensors, header


def _weights_header(payload: bytes) -> WeightsHeader:
    # A safetensors file starts with the 8-byte little-endian length of its JSON header.
    length = int.from_bytes(bytes(payload[:8]), "little")
    try:
        metadata = json.loads(bytes(payload[8:8 + length]))["__metadata__"][_METADATA_KEY]
        fields = json.loads(metadata)
    except (KeyError, TypeError, ValueError) as error:
        raise WireError(f"weights payload has no {_METADATA_KEY} header ({error!r})") from error
    if not isinstance(fields, dict):
        raise WireError(f"weights payload's {_METADATA_KEY} header is not a JSON object")
    if fields.pop("format", None) != WEIGHTS_FORMAT:
        raise WireError(f"weights payload is not {WEIGHTS_FORMAT}")
    try:
        header = WeightsHeader(**fields)
    except TypeError as error:
        raise WireError(f"weights header does not fit: {error}") from error
    for name, kind in (("task", str), ("obs_size", int), ("action_size", int), ("hidden_size", int),
                       ("policy_version", int), ("updates", int)):
        value = getattr(header, name)
        if not isinstance(value, kind) or isinstance(value, bool):
            raise WireError(f"weights header's {name} is {value!r}, not {kind.__name__}")
    for name in ("policy_version", "updates"):   # the learner's counts
        if getattr(header, name) < 0:
            raise WireError(f"weights header's {name} is {getattr(header, name)}, negative")
    return header


PROGRESS_LABEL = "sero_learner_progress/2"
"""Label of a progress array (std_msgs/Float64MultiArray): what the learner took from one robot,
every ``progress_period_s`` and, with ``sync_updates``, after each transition::

    [acknowledged_sequence, buffer_size, updates, policy_version, alpha, failed]

``acknowledged_sequence``: the last of that robot's transitions the learner took, stored or
refused (0: none since it started); with ``sync_updates`` sent once the updates owed for it
have begun. ``failed``: 1 once the learner failed (it learns no more; its alpha may then be
NaN), else 0."""


@dataclass(frozen=True)
class LearnerProgress:
    acknowledged_sequence: int
    buffer_size: int
    updates: int
    policy_version: int
    alpha: float
    failed: bool


def encode_progress(progress: LearnerProgress) -> list[float]:
    """The values of a progress array (PROGRESS_LABEL's layout)."""
    return [float(progress.acknowledged_sequence), float(progress.buffer_size), float(progress.updates),
            float(progress.policy_version), float(progress.alpha), float(progress.failed)]


_PROGRESS_LABEL_1 = "sero_learner_progress/1"
"""An older learner_node's progress (5 values, no failure flag), read as not failed: the two
ends of a remote learner are often on different machines, updated at different times."""


def decode_progress(data: Sequence[float] | np.ndarray, label: str) -> LearnerProgress:
    """The progress in ``data`` (with its layout ``label``; an older learner's too); WireError
    for another label, or unless the four counts are non-negative integers and ``failed`` is 0
    or 1 (alpha may be anything: NaN once the learner failed)."""
    values = np.asarray(data, dtype=np.float64)
    if label == _PROGRESS_LABEL_1 and len(values) == 5:
        values = np.append(values, 0.0)
    elif label != PROGRESS_LABEL:
        raise WireError(f"progress labelled {label!r}, expected {PROGRESS_LABEL!r}")
    counts = values[:4]
    if (len(values) != 6 or not np.isfinite(counts).all() or (counts < 0).any()
            or (counts != np.floor(counts)).any() or values[5] not in (0.0, 1.0)):
        raise WireError(f"progress {list(values)} is not "
                        "[sequence, buffer_size, updates, policy_version, alpha, failed]")
    sequence, buffer_size, updates, version, alpha, failed = values
    return LearnerProgress(int(sequence), int(buffer_size), int(updates), int(version), float(alpha), bool(failed))
