"""The wire format between policy_node and learner_node (sero_ros.core.wire), no ROS:
transitions, weights and progress round trip, and every malformed or foreign one is refused
with a WireError naming the problem."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from safetensors.torch import save

from sero_ros.core.networks import GaussianPolicy
from sero_ros.core.wire import (PROGRESS_LABEL, TRANSITION_VERSION, WEIGHTS_FORMAT, LearnerProgress, WeightsHeader,
                                WireError, decode_progress, decode_transition, decode_weights, encode_progress,
                                encode_transition, encode_weights, transition_label, transition_length)

TASK = "half_cheetah"
OBS, ACT, HIDDEN = 2, 1, 8

# One hand-made transition (obs 2, action 1) and its array, element by element.
FIELDS = dict(sequence=7, obs=np.array([0.5, -1.5]), action=np.array([0.25]), next_obs=np.array([2.0, 3.0]),
              task_reward=-0.75, terminated=True, in_distribution=False, uncertainty=0.125,
              next_uncertainty=0.375)
EXPECTED = [1.0, 2.0, 1.0, 7.0,      # version, obs_size, action_size, sequence
            0.5, -1.5,               # obs
            0.25,                    # action
            2.0, 3.0,                # next_obs
            -0.75, 1.0, 0.0,         # task_reward, terminated, in_distribution
            0.125, 0.375]            # uncertainty, next_uncertainty
REWARD, TERMINATED, IN_DISTRIBUTION = 9, 10, 11   # indices in EXPECTED
ACTION_RANGE = dict(action_low=np.array([-1.0]), action_high=np.array([1.0]))


def _encoded(**changes) -> np.ndarray:
    return encode_transition(**{**FIELDS, **changes})


def _decode(data, label: str = transition_label(TASK), obs_size: int = OBS, action_size: int = ACT):
    return decode_transition(data, label, TASK, obs_size, action_size, **ACTION_RANGE)


def _with(index: int, value: float) -> np.ndarray:
    data = _encoded()
    data[index] = value
    return data


# --- transitions -------------------------------------------------------------------------
def test_the_label_names_the_format_version_and_the_task() -> None:
    assert TRANSITION_VERSION == 1
    assert transition_label("half_cheetah") == "sero_transition/1/half_cheetah"
    assert transition_label("ant") == "sero_transition/1/ant"


def test_a_transition_of_obs_2_action_1_is_14_values_in_the_documented_order() -> None:
    assert transition_length(OBS, ACT) == 4 + 2 * 2 + 1 + 5 == 14
    data = _encoded()
    assert data.dtype == np.float64 and data.shape == (14,)
    assert data.tolist() == EXPECTED


def test_a_transition_decodes_to_the_values_and_flags_it_was_encoded_from() -> None:
    transition = _decode(_encoded())
    assert transition.sequence == 7 and isinstance(transition.sequence, int)
    assert transition.obs.tolist() == [0.5, -1.5]
    assert transition.action.tolist() == [0.25]
    assert transition.next_obs.tolist() == [2.0, 3.0]
    assert transition.task_reward == -0.75
    assert transition.terminated is True and transition.in_distribution is False
    assert (transition.uncertainty, transition.next_uncertainty) == (0.125, 0.375)


def test_the_other_flag_values_round_trip_too() -> None:
    transition = _decode(_encoded(terminated=False, in_distribution=True))
    assert transition.terminated is False and transition.in_distribution is True


def test_a_transition_arriving_as_a_list_decodes_like_the_array() -> None:
    # std_msgs' data field can come as a Python sequence, not an ndarray.
    transition = _decode(EXPECTED)
    assert transition.sequence == 7 and transition.next_obs.tolist() == [2.0, 3.0]


@pytest.mark.parametrize("label, named", [
    (transition_label("ant"), "sero_transition/1/ant"),                  # another robot's stream
    ("sero_transition/2/half_cheetah", "sero_transition/2/half_cheetah"),  # another format version
    ("", "''"),
])
def test_a_transition_with_another_label_is_refused(label: str, named: str) -> None:
    with pytest.raises(WireError, match=f"labelled .*{named}.*expected 'sero_transition/1/half_cheetah'"):
        _decode(_encoded(), label=label)


def test_a_transition_of_another_format_version_is_refused() -> None:
    with pytest.raises(WireError, match="format version 2, this node reads 1"):
        _decode(_with(0, 2.0))


@pytest.mark.parametrize("obs_size, action_size", [(3, 1), (2, 2)])
def test_a_transition_of_another_robots_sizes_is_refused(obs_size: int, action_size: int) -> None:
    with pytest.raises(WireError, match=f"obs 2 / action 1 values, {TASK} has {obs_size} / {action_size}"):
        _decode(_encoded(), obs_size=obs_size, action_size=action_size)


@pytest.mark.parametrize("data, length", [
    (np.append(EXPECTED, 0.0), 15),   # one value too many
    (np.array(EXPECTED[:-1]), 13),    # one value short
])
def test_a_transition_of_the_wrong_length_is_refused(data: np.ndarray, length: int) -> None:
    with pytest.raises(WireError, match=f"transition of {length} values, {TASK} needs 14"):
        _decode(data)


def test_a_transition_shorter_than_its_header_is_refused() -> None:
    with pytest.raises(WireError, match="3 values: shorter than its header"):
        _decode(EXPECTED[:3])
    with pytest.raises(WireError, match="0 values"):
        _decode([])


@pytest.mark.parametrize("index, value, shown", [
    (4, math.nan, "nan at index 4"),        # obs[0]
    (8, math.inf, "inf at index 8"),        # next_obs[1]
    (REWARD, math.inf, "inf at index 9"),   # task_reward
    (REWARD, -math.inf, "-inf at index 9"),
    (13, math.nan, "nan at index 13"),      # next_uncertainty, the last value
])
def test_a_transition_holding_a_non_finite_value_is_refused_naming_where(index: int, value: float,
                                                                          shown: str) -> None:
    with pytest.raises(WireError, match=f"transition 7 holds {shown}"):
        _decode(_with(index, value))


@pytest.mark.parametrize("index", [4, 6, 8, REWARD])   # obs[0], the action, next_obs[1], the reward
def test_a_transition_beyond_the_value_bound_is_refused_naming_where(index: int) -> None:
    """Finite in float32 but no physical step: stored, it made every update that sampled it
    overflow, and learning stopped for good."""
    with pytest.raises(WireError, match=f"transition 7 holds 1e\\+30 at index {index}, beyond the bound 1e\\+06"):
        decode_transition(_with(index, 1e30), transition_label(TASK), TASK, OBS, ACT, value_bound=1e6,
                          **ACTION_RANGE)
    within = -1.0 if index == 6 else -1e6   # the action's own range is narrower
    assert decode_transition(_with(index, within), transition_label(TASK), TASK, OBS, ACT, value_bound=1e6,
                             **ACTION_RANGE)


@pytest.mark.parametrize("value", [1.5, -1.01, 1.0 + 1e-5])
def test_an_action_outside_the_action_range_is_refused_naming_it(value: float) -> None:
    """No policy node sends one (it clips to the range): stored, it would teach the critic a
    step that never happened."""
    with pytest.raises(WireError, match=rf"transition 7 holds action {value:g} at index 6 \(action 0\), "
                                        r"outside the action range \[-1, 1\]"):
        _decode(_with(6, value))


def test_an_action_at_the_range_or_a_rounding_beyond_it_is_taken() -> None:
    for value in (-1.0, 1.0, 1.0 + 1e-9, -1.0 - 1e-9):
        assert _decode(_with(6, value)).action.tolist() == [value]


def test_the_action_range_is_checked_per_action() -> None:
    low, high = np.array([-1.0, 0.0]), np.array([1.0, 0.5])
    data = encode_transition(**{**FIELDS, "action": np.array([0.75, 0.75])})
    with pytest.raises(WireError, match=r"action 0.75 at index 7 \(action 1\), outside the action range \[0, 0.5\]"):
        decode_transition(data, transition_label(TASK), TASK, OBS, 2, action_low=low, action_high=high)


@pytest.mark.parametrize("index, value", [(4, math.nan), (6, 2.0), (REWARD, 1e30), (TERMINATED, 0.5)],
                         ids=["nan obs", "action out of range", "beyond the bound", "flag"])
def test_a_refused_transition_of_this_stream_carries_its_sequence_number(index: int, value: float) -> None:
    """The learner acknowledges it, so that a lock-step sender does not wait for it."""
    with pytest.raises(WireError) as refused:
        decode_transition(_with(index, value), transition_label(TASK), TASK, OBS, ACT, value_bound=1e6,
                          **ACTION_RANGE)
    assert refused.value.sequence == 7


@pytest.mark.parametrize("data, label", [
    (_with(0, 2.0), transition_label(TASK)),   # another format version
    (_encoded(), transition_label("ant")),     # another robot's stream
    (np.array(EXPECTED[:-1]), transition_label(TASK)),
    (_with(3, 2.5), transition_label(TASK)),
], ids=["version", "label", "length", "sequence"])
def test_a_transition_not_readable_as_this_streams_carries_no_sequence_number(data, label: str) -> None:
    with pytest.raises(WireError) as refused:
        _decode(data, label=label)
    assert refused.value.sequence is None


@pytest.mark.parametrize("sequence", [0.0, -3.0, 2.5, math.nan, math.inf])
def test_a_transition_whose_sequence_is_not_a_positive_integer_is_refused(sequence: float) -> None:
    with pytest.raises(WireError, match=f"sequence number {sequence:g} is not a positive integer"):
        _decode(_with(3, sequence))


def test_sequence_1_is_the_first_accepted() -> None:
    assert _decode(_with(3, 1.0)).sequence == 1


@pytest.mark.parametrize("index, name, value", [
    (TERMINATED, "terminated", 0.5), (TERMINATED, "terminated", -1.0),
    (IN_DISTRIBUTION, "in_distribution", 2.0),
])
def test_a_flag_other_than_0_or_1_is_refused(index: int, name: str, value: float) -> None:
    with pytest.raises(WireError, match=f"transition 7: {name} is {value:g}, not 0 or 1"):
        _decode(_with(index, value))


# --- weights -----------------------------------------------------------------------------
def _policy(seed: int = 0, obs_size: int = OBS, hidden_size: int = HIDDEN) -> GaussianPolicy:
    torch.manual_seed(seed)
    return GaussianPolicy(obs_size, ACT, hidden_size)


def _header(task: str = TASK, obs_size: int = OBS, hidden_size: int = HIDDEN, **changes) -> WeightsHeader:
    return WeightsHeader(**{**dict(task=task, obs_size=obs_size, action_size=ACT, hidden_size=hidden_size,
                                   policy_version=3, updates=120), **changes})


def _payload(tensors: dict[str, torch.Tensor], fields: dict | None) -> bytes:
    """A safetensors payload built by hand: ``fields`` as the metadata header (none when None)."""
    metadata = None if fields is None else {"sero_weights": json.dumps(fields)}
    return save({name: tensor.contiguous() for name, tensor in tensors.items()}, metadata=metadata)


def _fields(**changes) -> dict:
    return {"format": WEIGHTS_FORMAT, **_header().__dict__, **changes}


def test_weights_round_trip_with_their_header() -> None:
    policy = _policy(seed=1)
    tensors, header = decode_weights(encode_weights(policy, _header()), _policy(seed=2), TASK)
    assert header == WeightsHeader(TASK, OBS, ACT, HIDDEN, policy_version=3, updates=120)
    expected = policy.state_dict()
    assert set(tensors) == set(expected)   # every parameter and buffer (action_scale, action_bias)
    for name, tensor in expected.items():
        assert torch.equal(tensors[name], tensor), name
    # ... and they are not simply the reference's own: the two policies differ.
    assert not torch.equal(tensors["heads.weight"], _policy(seed=2).state_dict()["heads.weight"])


def test_weights_decode_from_a_bytearray_as_from_bytes() -> None:
    # A UInt8MultiArray's data may come as a bytearray / array of bytes.
    payload = bytearray(encode_weights(_policy(), _header()))
    _, header = decode_weights(payload, _policy(), TASK)
    assert header.policy_version == 3


def test_weights_for_another_task_are_refused() -> None:
    payload = encode_weights(_policy(), _header(task="ant"))
    with pytest.raises(WireError, match=f"weights for ant, this policy is for {TASK}"):
        decode_weights(payload, _policy(), TASK)


@pytest.mark.parametrize("obs_size, hidden_size, sizes", [
    (OBS, 16, r"\(2, 1, 16\)"),   # another hidden size
    (3, HIDDEN, r"\(3, 1, 8\)"),  # another robot's observation
])
def test_weights_of_another_size_are_refused(obs_size: int, hidden_size: int, sizes: str) -> None:
    other = _policy(obs_size=obs_size, hidden_size=hidden_size)
    payload = encode_weights(other, _header(obs_size=obs_size, hidden_size=hidden_size))
    with pytest.raises(WireError, match=f"sizes {sizes}, this policy has \\(2, 1, 8\\)"):
        decode_weights(payload, _policy(), TASK)


def test_weights_whose_tensors_do_not_have_the_shapes_their_header_claims_are_refused() -> None:
    payload = encode_weights(_policy(obs_size=3), _header())   # header: obs 2; tensors: obs 3 (fc1 only)
    with pytest.raises(WireError, match=r"tensor encoder.fc1.weight has shape \(8, 3\), the policy needs \(8, 2\)"):
        decode_weights(payload, _policy(), TASK)


@pytest.mark.parametrize("payload", [b"", np.random.default_rng(0).bytes(64), b"not safetensors"],
                         ids=["empty", "random", "text"])
def test_a_payload_that_is_not_safetensors_is_refused(payload: bytes) -> None:
    with pytest.raises(WireError, match=f"payload of {len(payload)} bytes is no safetensors data"):
        decode_weights(payload, _policy(), TASK)


@pytest.mark.parametrize("value", [math.nan, math.inf])
def test_weights_holding_a_non_finite_value_are_refused(value: float) -> None:
    policy = _policy()
    with torch.no_grad():
        policy.heads.bias[1] = value
    with pytest.raises(WireError, match="weights tensor heads.bias holds non-finite values"):
        decode_weights(encode_weights(policy, _header()), _policy(), TASK)


def test_weights_of_another_dtype_are_refused() -> None:
    """float64 1e300 is finite; copied into the float32 policy it is inf, and every command NaN."""
    tensors = {name: t.double() for name, t in _policy().state_dict().items()}
    tensors["heads.bias"][0] = 1e300
    with pytest.raises(WireError, match="weights tensor .* is torch.float64, the policy holds torch.float32"):
        decode_weights(_payload(tensors, _fields()), _policy(), TASK)


@pytest.mark.parametrize("field, value", [("policy_version", "not-a-number"), ("updates", 2.5),
                                          ("obs_size", True), ("task", 3)])
def test_a_header_field_of_the_wrong_type_is_refused(field: str, value) -> None:
    with pytest.raises(WireError, match=f"weights header's {field} is"):
        decode_weights(_payload(_policy().state_dict(), _fields(**{field: value})), _policy(), TASK)


@pytest.mark.parametrize("field", ["policy_version", "updates"])
def test_a_negative_count_in_the_header_is_refused(field: str) -> None:
    with pytest.raises(WireError, match=f"weights header's {field} is -1, negative"):
        decode_weights(_payload(_policy().state_dict(), _fields(**{field: -1})), _policy(), TASK)
    _, header = decode_weights(_payload(_policy().state_dict(), _fields(**{field: 0})), _policy(), TASK)
    assert getattr(header, field) == 0


def test_the_hand_made_payload_is_a_valid_one() -> None:
    # The control of the refusals below: built by hand, with everything in place, it decodes.
    tensors, header = decode_weights(_payload(_policy().state_dict(), _fields()), _policy(), TASK)
    assert header == _header() and set(tensors) == set(_policy().state_dict())


def test_a_safetensors_payload_without_the_metadata_header_is_refused() -> None:
    with pytest.raises(WireError, match="has no sero_weights header"):
        decode_weights(_payload(_policy().state_dict(), None), _policy(), TASK)


@pytest.mark.parametrize("metadata", ["[1]", '"x"', "3"])
def test_a_metadata_header_that_is_json_but_no_object_is_refused(metadata: str) -> None:
    payload = save({name: t.contiguous() for name, t in _policy().state_dict().items()},
                   metadata={"sero_weights": metadata})
    with pytest.raises(WireError, match="is not a JSON object"):
        decode_weights(payload, _policy(), TASK)


def test_a_payload_of_another_format_is_refused() -> None:
    with pytest.raises(WireError, match=f"is not {WEIGHTS_FORMAT}"):
        decode_weights(_payload(_policy().state_dict(), _fields(format="sero_policy_weights/2")), _policy(), TASK)
    without_format = {name: value for name, value in _fields().items() if name != "format"}
    with pytest.raises(WireError, match=f"is not {WEIGHTS_FORMAT}"):
        decode_weights(_payload(_policy().state_dict(), without_format), _policy(), TASK)


def test_a_header_with_a_field_missing_or_unknown_is_refused() -> None:
    missing = {name: value for name, value in _fields().items() if name != "updates"}
    with pytest.raises(WireError, match="header does not fit.*updates"):
        decode_weights(_payload(_policy().state_dict(), missing), _policy(), TASK)
    with pytest.raises(WireError, match="header does not fit.*colour"):
        decode_weights(_payload(_policy().state_dict(), _fields(colour="red")), _policy(), TASK)


def test_weights_with_a_tensor_missing_or_one_too_many_are_refused() -> None:
    tensors = dict(_policy().state_dict())
    missing = {name: tensor for name, tensor in tensors.items() if name != "heads.bias"}
    with pytest.raises(WireError, match="do not match the policy's"):
        decode_weights(_payload(missing, _fields()), _policy(), TASK)
    extra = {**tensors, "heads.extra": torch.zeros(2)}
    with pytest.raises(WireError, match="'heads.extra'.*do not match the policy's"):
        decode_weights(_payload(extra, _fields()), _policy(), TASK)
    renamed = {("heads.bias_" if name == "heads.bias" else name): tensor for name, tensor in tensors.items()}
    with pytest.raises(WireError, match="do not match the policy's"):
        decode_weights(_payload(renamed, _fields()), _policy(), TASK)


# --- progress ----------------------------------------------------------------------------
PROGRESS = LearnerProgress(acknowledged_sequence=12, buffer_size=340, updates=56, policy_version=3, alpha=0.5,
                           failed=False)


def test_progress_is_six_values_in_the_documented_order_and_round_trips() -> None:
    assert PROGRESS_LABEL == "sero_learner_progress/2"
    data = encode_progress(PROGRESS)
    assert data == [12.0, 340.0, 56.0, 3.0, 0.5, 0.0]
    decoded = decode_progress(data, PROGRESS_LABEL)
    assert decoded == PROGRESS
    assert all(isinstance(value, int) for value in (decoded.acknowledged_sequence, decoded.buffer_size,
                                                    decoded.updates, decoded.policy_version))


def test_progress_of_a_learner_that_took_nothing_yet_decodes() -> None:
    assert decode_progress([0.0, 0.0, 0.0, 0.0, 1.0, 0.0], PROGRESS_LABEL) == LearnerProgress(0, 0, 0, 0, 1.0, False)


@pytest.mark.parametrize("alpha", [0.5, math.nan, math.inf])
def test_progress_of_a_failed_learner_decodes_with_whatever_alpha_it_was_left_with(alpha: float) -> None:
    failed = LearnerProgress(12, 340, 56, 3, alpha, failed=True)
    data = encode_progress(failed)
    assert data[5] == 1.0
    decoded = decode_progress(data, PROGRESS_LABEL)
    assert decoded.failed is True and decoded.updates == 56
    assert decoded.alpha == alpha or (math.isnan(alpha) and math.isnan(decoded.alpha))


@pytest.mark.parametrize("label", ["sero_learner_progress/3", transition_label(TASK), ""])
def test_progress_with_another_label_is_refused(label: str) -> None:
    with pytest.raises(WireError, match=f"progress labelled {label!r}, expected 'sero_learner_progress/2'"):
        decode_progress(encode_progress(PROGRESS), label)


def test_an_older_learners_progress_reads_as_not_failed() -> None:
    """Format 1 (before the failure flag), from a learner_node on a machine not updated yet."""
    decoded = decode_progress([12.0, 340.0, 56.0, 3.0, 0.5], "sero_learner_progress/1")
    assert decoded == LearnerProgress(12, 340, 56, 3, 0.5, failed=False)
    with pytest.raises(WireError, match="labelled 'sero_learner_progress/1'"):   # its own length only
        decode_progress([12.0, 340.0, 56.0, 3.0, 0.5, 1.0], "sero_learner_progress/1")


@pytest.mark.parametrize("data", [
    [12.0, 340.0, 56.0, 3.0, 0.5],             # one short (the format before the failure flag)
    [12.0, 340.0, 56.0, 3.0, 0.5, 0.0, 1.0],   # one too many
    [],
    [-1.0, 340.0, 56.0, 3.0, 0.5, 0.0],        # negative sequence
    [12.0, -1.0, 56.0, 3.0, 0.5, 0.0],         # negative buffer size
    [12.0, 340.0, -1.0, 3.0, 0.5, 0.0],        # negative updates
    [12.0, 340.0, 56.0, -1.0, 0.5, 0.0],       # negative policy version
    [math.nan, 340.0, 56.0, 3.0, 0.5, 0.0],
    [12.0, math.inf, 56.0, 3.0, 0.5, 0.0],
    [2.5, 340.0, 56.0, 3.0, 0.5, 0.0],         # a count that is no integer
    [12.0, 340.0, 56.0, 3.0, 0.5, 0.5],        # failed neither 0 nor 1
    [12.0, 340.0, 56.0, 3.0, 0.5, math.nan],
], ids=["5 values", "7 values", "empty", "sequence -1", "buffer -1", "updates -1", "version -1",
        "sequence nan", "buffer inf", "sequence 2.5", "failed 0.5", "failed nan"])
def test_malformed_progress_is_refused(data: list[float]) -> None:
    with pytest.raises(WireError, match=r"is not \[sequence, buffer_size, updates, policy_version, alpha, failed\]"):
        decode_progress(data, PROGRESS_LABEL)
