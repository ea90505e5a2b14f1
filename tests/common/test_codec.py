"""The codec: round trips, and every malformed payload is a CodecError, never another exception."""

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common import codec
from common.errors import CodecError
from common.messages import AgentMetrics, Command, PlanMessage, VehicleStates

SAMPLES = [
    VehicleStates(sender="lab", step=3, sim_time_ns=600_000_000, states=np.arange(15.0).reshape(3, 5)),
    PlanMessage(sender=1, step=3, outer=0, round=2, phase=0, vehicle_ids=np.array([0, 1], dtype=np.int64),
                plans=np.random.default_rng(0).normal(size=(2, 16, 5)), consistent=True),
    Command(sender=1, step=3, vehicle_id=1, start_time_ns=0, dt_ns=200_000_000, inputs=np.ones((15, 2))),
    AgentMetrics(sender=1, step=3, computation_time_ns=5, solver_time_ns=4, sync_rounds=2, outer_iterations=1,
                 solver_failures=0, fallback=False, deadline_missed=False, inconsistency_m=1e-5, neighbours=(0, 2)),
]


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip_is_exact(msg):
    back = codec.decode(codec.encode(msg), type(msg))
    for name in msg.__dataclass_fields__:
        a, b = getattr(msg, name), getattr(back, name)
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and np.array_equal(a, b)
        else:
            assert a == b


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_every_truncation_is_rejected(msg):
    raw = codec.encode(msg)
    for cut in range(0, len(raw), max(1, len(raw) // 40)):
        with pytest.raises(CodecError):
            codec.decode(raw[:cut])


@given(st.binary(max_size=300))
@settings(max_examples=300)
def test_random_bytes_never_raise_anything_but_codec_error(data):
    try:
        codec.decode(data)
    except CodecError:
        pass


def test_wrong_type_schema_and_fields():
    raw = codec.encode(SAMPLES[0])
    with pytest.raises(CodecError, match="expected a Command"):
        codec.decode(raw, Command)
    obj = msgpack.unpackb(raw)
    obj["v"] = 99
    with pytest.raises(CodecError, match="schema version 99"):
        codec.decode(msgpack.packb(obj))
    obj = msgpack.unpackb(raw)
    del obj["f"]["step"]
    with pytest.raises(CodecError, match="fields"):
        codec.decode(msgpack.packb(obj))
    obj = msgpack.unpackb(raw)
    obj["f"]["states"]["nd"][1] = [4, 5]  # shape that does not match the bytes
    with pytest.raises(CodecError, match="needs"):
        codec.decode(msgpack.packb(obj))
    bad = PlanMessage(sender=1, step=0, outer=0, round=0, phase=0, vehicle_ids=np.zeros(1, dtype=np.int64),
                      plans=np.full((1, 2, 5), np.nan))
    with pytest.raises(CodecError, match="NaN"):
        codec.decode(codec.encode(bad))


def test_a_field_added_later_with_a_default_may_be_missing_an_unknown_one_may_not():
    # logs written before VehicleStates.command_steps and PlanMessage.turns_until existed still decode
    obj = msgpack.unpackb(codec.encode(SAMPLES[0]))
    del obj["f"]["command_steps"]
    old = codec.decode(msgpack.packb(obj), VehicleStates)
    assert old.command_step(0) is None and old.step == 3
    obj = msgpack.unpackb(codec.encode(SAMPLES[1]))
    del obj["f"]["turns_until"]
    assert codec.decode(msgpack.packb(obj), PlanMessage).turns_until == -1
    obj["f"]["surprise"] = 1
    with pytest.raises(CodecError, match="fields"):
        codec.decode(msgpack.packb(obj))


@pytest.mark.parametrize("msg", SAMPLES[:3], ids=lambda m: type(m).__name__)
def test_an_array_of_the_wrong_number_of_dimensions_is_refused(msg):
    for name, value in vars(msg).items():
        if isinstance(value, np.ndarray) and value.size:
            for bad in (value[None], value.reshape(-1)) if value.ndim > 1 else (value[None],):  # one dimension more or fewer
                wrong = codec.encode(type(msg)(**{**vars(msg), name: np.asarray(bad)}))
                with pytest.raises(CodecError, match=f"{type(msg).__name__}.{name}: an array of"):
                    codec.decode(wrong)
