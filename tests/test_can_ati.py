"""ATI CAN F/T sensor: byte-exact codec transcripts, properties, and the driver against the
emulated sensor over python-can ``virtual`` in one process."""

from __future__ import annotations

import time
import uuid

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.can.ati import (
    OP_COUNTS_PER_UNIT,
    OP_SERIAL,
    OP_UNIT_CODES,
    STATUS_ANY_ERROR,
    STATUS_GAUGE_SATURATION,
    AtiFtSensor,
    DeviceAbsentError,
    DeviceProtocolError,
    FtSensorConfig,
    decode_counts_per_unit,
    decode_gauge_frames,
    decode_matrix_row,
    decode_serial,
    decode_unit_codes,
    encode_gauge_frames,
    encode_matrix_row,
    frame_id,
    gauge_request,
    gauges_to_wrench,
    is_saturated,
    matrix_row_request,
    request,
    set_calibration_request,
    status_errors,
)
from common.hal import HalError
from sim.can_devices.ati.sensor import (
    DEFAULT_COUNTS_PER_FORCE,
    DEFAULT_COUNTS_PER_TORQUE,
    AtiSensorEmulator,
    default_calibration,
)

BASE = 0x20
TIMEOUT = 2.0  # generous: a virtual bus answers in microseconds
CPU = np.array([DEFAULT_COUNTS_PER_FORCE] * 3 + [DEFAULT_COUNTS_PER_TORQUE] * 3, dtype=float)


def quantization_bound(matrix: np.ndarray, counts: float = 0.5) -> np.ndarray:
    """Largest wrench error (N, N m) from an error of ``counts`` on every gauge."""
    return counts * np.abs(matrix).sum(axis=1) / CPU + 1e-9


# -- codec transcripts --------------------------------------------------------------------------


def test_frame_ids():
    assert frame_id(0x20, 0x0) == 0x200
    assert frame_id(0x20, 0xF) == 0x20F
    assert frame_id(0x7F, 0x7) == 0x7F7
    assert frame_id(0x00, 0x5) == 0x005
    for base, op in ((0x80, 0), (-1, 0), (0x20, 0x10)):
        with pytest.raises(ValueError):
            frame_id(base, op)


def test_request_frames():
    msg = gauge_request(BASE)
    assert (msg.arbitration_id, bytes(msg.data), msg.is_extended_id) == (0x200, b"\x00", False)
    msg = matrix_row_request(BASE, 3)
    assert (msg.arbitration_id, bytes(msg.data)) == (0x202, b"\x03")
    msg = set_calibration_request(BASE, 5)
    assert (msg.arbitration_id, bytes(msg.data)) == (0x206, b"\x05")
    assert request(BASE, OP_SERIAL).arbitration_id == 0x205
    assert request(BASE, OP_COUNTS_PER_UNIT).arbitration_id == 0x207
    assert request(BASE, OP_UNIT_CODES).arbitration_id == 0x208
    with pytest.raises(ValueError):
        matrix_row_request(BASE, 6)
    with pytest.raises(ValueError):
        set_calibration_request(BASE, 16)


def test_gauge_frames_transcript():
    # first: status 0x0000, g0 = 1000, g2 = -2, g4 = 32767; second: g1 = -32768, g3 = 0, g5 = 258
    first = bytes.fromhex("0000 03E8 FFFE 7FFF")
    second = bytes.fromhex("8000 0000 0102")
    gauges, status = decode_gauge_frames(first, second)
    assert gauges == (1000, -32768, -2, 0, 32767, 258) and status == 0
    assert encode_gauge_frames(0, gauges) == (first, second)
    gauges, status = decode_gauge_frames(bytes.fromhex("8801 0001 0002 0003"),
                                         bytes.fromhex("FFFF FFFE FFFD"))
    assert gauges == (1, -1, 2, -2, 3, -3) and status == 0x8801
    with pytest.raises(ValueError):
        decode_gauge_frames(first[:7], second)
    with pytest.raises(ValueError):
        decode_gauge_frames(first, second + b"\x00\x00")


def test_matrix_row_transcript():
    frames = [bytes.fromhex("3F800000 C0200000"),  # 1.0, -2.5
              bytes.fromhex("00000000 42C80000"),  # 0.0, 100.0
              bytes.fromhex("3E000000 BD800000")]  # 0.125, -0.0625
    row = decode_matrix_row(frames)
    assert row.tolist() == [1.0, -2.5, 0.0, 100.0, 0.125, -0.0625]
    assert list(encode_matrix_row(row)) == frames
    with pytest.raises(ValueError):
        decode_matrix_row(frames[:2])
    with pytest.raises(ValueError):
        decode_matrix_row([bytes.fromhex("7FC00000 00000000")] + frames[1:])  # NaN


def test_counts_serial_units_transcripts():
    assert decode_counts_per_unit(bytes.fromhex("000F4240 000F4240")) == (1_000_000, 1_000_000)
    assert decode_counts_per_unit(bytes.fromhex("00000001 00000100")) == (1, 256)
    with pytest.raises(ValueError):
        decode_counts_per_unit(bytes.fromhex("00000000 00000001"))
    assert decode_serial(b"FT12345\x00") == "FT12345"
    assert decode_serial(b"FT123456") == "FT123456"
    with pytest.raises(ValueError):
        decode_serial(b"FT1")
    assert decode_unit_codes(bytes.fromhex("0203")) == (2, 3)
    assert decode_unit_codes(bytes.fromhex("0101")) == (1, 1)
    with pytest.raises(ValueError):
        decode_unit_codes(bytes.fromhex("0703"))


def test_status_bits():
    assert status_errors(0) == []
    assert status_errors(0x8800) == ["sensor temperature too high", "any error"]
    assert status_errors(0x0041) == ["watchdog reset", "bad active calibration"]
    assert status_errors(1 << 13) == ["reserved bit 13"]
    assert status_errors(STATUS_GAUGE_SATURATION) == ["gauge saturated"]


def test_saturation_detection():
    assert not is_saturated((0, 100, -100, 32766, -32767, 5), 0)
    assert is_saturated((0, 0, 0, 32767, 0, 0), 0)
    assert is_saturated((0, 0, -32768, 0, 0, 0), 0)
    assert is_saturated((0,) * 6, STATUS_GAUGE_SATURATION)


def test_gauges_to_wrench_by_hand():
    matrix = np.diag([2.0, 2.0, 2.0, 3.0, 3.0, 3.0])
    matrix[0, 5] = 1.0
    gauges = [10, 20, 30, 40, 50, 60]
    bias = [0, 0, 0, 0, 0, 10]
    # gauges - bias = [10 20 30 40 50 50]; M @ = [70 40 60 120 150 150]; / [2 2 2 3 3 3]
    wrench = gauges_to_wrench(gauges, matrix, cpf=2.0, cpt=3.0, bias=bias)
    assert wrench.tolist() == [35.0, 20.0, 30.0, 40.0, 50.0, 50.0]
    assert gauges_to_wrench(gauges, matrix, 2.0, 3.0)[5] == 60.0


# -- properties ---------------------------------------------------------------------------------

int16 = st.integers(-32768, 32767)


@given(status=st.integers(0, 0xFFFF), gauges=st.lists(int16, min_size=6, max_size=6))
def test_gauge_frames_round_trip(status, gauges):
    first, second = encode_gauge_frames(status, gauges)
    assert len(first) == 8 and len(second) == 6
    assert decode_gauge_frames(first, second) == (tuple(gauges), status)


@given(st.lists(st.floats(width=32, allow_nan=False, allow_infinity=False), min_size=6,
                max_size=6))
def test_matrix_row_round_trip(row):
    assert decode_matrix_row(encode_matrix_row(row)).tolist() == row


rated = np.array([500.0, 500.0, 900.0, 20.0, 20.0, 20.0])


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-0.3, 0.3), min_size=6, max_size=6))
def test_emulated_gauges_invert_within_quantization(fraction):
    wrench = np.array(fraction) * rated
    emulator = AtiSensorEmulator(bus=None, base_id=BASE, wrench_source=lambda: wrench)
    gauges, status = emulator.gauges()
    assert status == 0
    back = gauges_to_wrench(gauges, emulator.matrix, DEFAULT_COUNTS_PER_FORCE,
                            DEFAULT_COUNTS_PER_TORQUE)
    assert np.all(np.abs(back - wrench) <= quantization_bound(emulator.matrix))


def test_default_calibration_is_realistic():
    matrix = default_calibration()
    assert np.array_equal(matrix, matrix.astype(np.float32).astype(float))
    off_diagonal = matrix - np.diag(np.diag(matrix))
    assert np.count_nonzero(np.abs(off_diagonal) > 1.0) >= 20  # gauges mix every axis
    assert np.linalg.cond(matrix) < 100
    # about 20 000 gauge counts at the rated load, well inside the 16-bit range
    for axis in range(6):
        load = np.zeros(6)
        load[axis] = rated[axis]
        peak = np.abs(np.linalg.solve(matrix, load * CPU)).max()
        assert 15_000 < peak < 25_000


# -- driver against the emulator over python-can virtual ---------------------------------------


class Source:
    """The true wrench in the sensor frame (N, N m), settable by the test."""

    def __init__(self, wrench=(0.0,) * 6):
        self.wrench = np.array(wrench, dtype=float)

    def __call__(self):
        return self.wrench


@pytest.fixture
def bus_pair():
    channel = f"test-ati-{uuid.uuid4().hex}"
    buses = [can.Bus(interface="virtual", channel=channel) for _ in range(3)]
    yield buses  # host, device, a third node for garbage
    for bus in buses:
        bus.shutdown()


@pytest.fixture
def running(bus_pair):
    host, device, other = bus_pair
    source = Source()
    emulator = AtiSensorEmulator(device, BASE, source, serial="FT4242")
    emulator.start_thread()
    sensor = AtiFtSensor(FtSensorConfig(base_id=BASE), host)
    sensor.configure(timeout_s=TIMEOUT)
    yield sensor, emulator, source, host, other
    emulator.stop()


def sample(sensor: AtiFtSensor, host: can.BusABC):
    """One cycle as the loop runs it: request, read until the sample is complete."""
    for msg in sensor.request_frames():
        host.send(msg)
    deadline = time.monotonic() + TIMEOUT
    while not sensor.reading().fresh:
        msg = host.recv(timeout=max(0.0, deadline - time.monotonic()))
        assert msg is not None, "no answer from the emulated sensor"
        assert sensor.on_frame(msg)
    return sensor.reading()


def test_configure_reads_what_the_emulator_holds(running):
    sensor, emulator, *_ = running
    assert np.array_equal(sensor.calibration_matrix, emulator.matrix)
    assert sensor.serial_number == "FT4242"
    assert sensor.counts_per_force == DEFAULT_COUNTS_PER_FORCE
    assert sensor.counts_per_torque == DEFAULT_COUNTS_PER_TORQUE
    assert (sensor.force_unit, sensor.torque_unit) == ("N", "N m")
    # 1 calibration + serial + units + counts + 6 matrix rows
    assert emulator.requests == 10


@pytest.mark.parametrize("wrench", [
    (0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    (12.5, -30.0, 80.0, 0.7, -1.2, 0.35),
    (-200.0, 150.0, -400.0, -8.0, 6.5, -9.0),
    (0.0, 0.0, 0.0, 0.0, 0.0, 12.0),
])
def test_known_wrench_comes_back_within_quantization(running, wrench):
    sensor, emulator, source, host, _ = running
    source.wrench = np.array(wrench)
    r = sample(sensor, host)
    assert r.fresh and r.status == 0 and not r.saturated and sensor.fault is None
    assert r.wrench_sensor.shape == (6,)
    assert np.all(np.abs(r.wrench_sensor - source.wrench)
                  <= quantization_bound(emulator.matrix))


def test_fresh_only_after_both_responses(running):
    sensor, emulator, source, host, _ = running
    sample(sensor, host)
    sensor.request_frames()  # a new cycle whose request is never sent
    r = sensor.reading()
    assert not r.fresh and np.all(np.isfinite(r.wrench_sensor))


def test_tare_removes_a_constant_offset(bus_pair):
    host, device, _ = bus_pair
    tool = np.array([3.0, -2.0, 15.0, 0.2, 0.1, -0.05])  # a tool's weight, say
    source = Source(tool)
    emulator = AtiSensorEmulator(device, BASE, source,
                                 gauge_offsets=[350, -220, 180, -90, 410, -300])
    emulator.start_thread()
    try:
        sensor = AtiFtSensor(FtSensorConfig(base_id=BASE), host)
        sensor.configure(timeout_s=TIMEOUT)
        before = sample(sensor, host).wrench_sensor
        assert np.max(np.abs(before)) > 1.0  # offset and tool weight show
        sensor.tare(n_samples=16, timeout_s=TIMEOUT)
        assert not sensor.taring
        assert np.all(np.abs(sample(sensor, host).wrench_sensor)
                      <= quantization_bound(emulator.matrix, 1.0))
        push = np.array([5.0, 0.0, -20.0, 0.0, 0.3, 0.0])
        source.wrench = tool + push
        r = sample(sensor, host)
        assert np.all(np.abs(r.wrench_sensor - push) <= quantization_bound(emulator.matrix, 1.0))

        # the same tare armed in the loop, completed by the samples the loop reads
        bias = sensor.bias_gauges
        sensor.clear_tare()
        source.wrench = tool
        sensor.tare(n_samples=8)
        for _ in range(8):
            assert sensor.taring
            sample(sensor, host)
        assert not sensor.taring
        assert np.allclose(sensor.bias_gauges, bias, atol=1.0)
    finally:
        emulator.stop()


def test_saturation_is_a_fault(running):
    sensor, emulator, source, host, _ = running
    source.wrench = np.array([0.0, 0.0, 5000.0, 0.0, 0.0, 0.0])  # 5.5 x rated Fz
    r = sample(sensor, host)
    assert r.saturated
    assert r.status & STATUS_GAUGE_SATURATION and r.status & STATUS_ANY_ERROR
    assert "saturated" in sensor.fault and "0x20" in sensor.fault
    source.wrench = np.zeros(6)
    assert sample(sensor, host).status == 0 and sensor.fault is None


def test_saturated_samples_do_not_tare(running):
    sensor, emulator, source, host, _ = running
    source.wrench = np.array([0.0, 0.0, 5000.0, 0.0, 0.0, 0.0])
    with pytest.raises(HalError, match="0 of 4 good samples"):
        sensor.tare(n_samples=4, timeout_s=0.3)
    assert np.all(sensor.bias_gauges == 0)


def test_injected_status_is_a_fault(running):
    sensor, emulator, source, host, _ = running
    emulator.inject_status(1 << 11)
    r = sample(sensor, host)
    assert r.status == (1 << 11) | STATUS_ANY_ERROR and not r.saturated
    assert "sensor temperature too high" in sensor.fault
    emulator.inject_status(0)
    sample(sensor, host)
    assert sensor.fault is None


def test_garbage_frames_are_ignored_and_counted(running):
    sensor, emulator, source, host, other = running
    source.wrench = np.array([1.0, 2.0, 3.0, 0.1, 0.2, 0.3])
    good = sample(sensor, host).wrench_sensor
    garbage = [
        can.Message(arbitration_id=0x201, data=b"\x01\x02\x03", is_extended_id=False),  # short
        can.Message(arbitration_id=0x203, data=b"\x00" * 8, is_extended_id=False),  # unasked
        can.Message(arbitration_id=0x201, data=b"\x00" * 6, is_extended_id=False),  # unpaired
        can.Message(arbitration_id=0x7F0, data=b"\xAA" * 8, is_extended_id=False),  # foreign
        can.Message(arbitration_id=0x200, data=b"\x00" * 8, is_extended_id=True),  # extended
    ]
    for msg in garbage:
        other.send(msg)
    claimed = []
    for _ in garbage:
        msg = host.recv(timeout=TIMEOUT)
        assert msg is not None
        claimed.append(sensor.on_frame(msg))
    assert claimed == [True, True, True, False, False]
    assert sensor.counters.bad_frames == 2 and sensor.counters.unpaired_frames == 1
    r = sample(sensor, host)
    assert np.array_equal(r.wrench_sensor, good) and sensor.fault is None


def test_wrong_calibration_index_is_refused(bus_pair):
    host, device, _ = bus_pair
    emulator = AtiSensorEmulator(device, BASE, Source())
    emulator.start_thread()
    try:
        sensor = AtiFtSensor(FtSensorConfig(base_id=BASE, calibration_index=3), host)
        with pytest.raises(DeviceProtocolError, match="calibration 3"):
            sensor.configure(timeout_s=TIMEOUT)
    finally:
        emulator.stop()


def test_not_configured_refuses_to_sample(bus_pair):
    host, *_ = bus_pair
    sensor = AtiFtSensor(FtSensorConfig(base_id=BASE), host)
    with pytest.raises(HalError, match="configure"):
        sensor.request_frames()
    assert sensor.on_frame(can.Message(arbitration_id=0x200, data=b"\x00" * 8,
                                       is_extended_id=False))
    assert sensor.counters.bad_frames == 1 and sensor.counters.samples == 0


def test_absent_sensor_raises_quickly(bus_pair):
    host, *_ = bus_pair
    sensor = AtiFtSensor(FtSensorConfig(base_id=BASE), host)
    start = time.monotonic()
    with pytest.raises(DeviceAbsentError, match="0x20") as info:
        sensor.configure(timeout_s=0.3)
    assert time.monotonic() - start < 2.0
    assert isinstance(info.value, HalError)


def test_config_is_validated():
    with pytest.raises(ValueError, match="7 bits"):
        FtSensorConfig(base_id=0x200)
    with pytest.raises(ValueError, match="calibration_index"):
        FtSensorConfig(base_id=BASE, calibration_index=16)
