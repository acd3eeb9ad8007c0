"""Function-generator driver: exact SCPI per family, limits, errors, safety, pyvisa-sim."""

from __future__ import annotations

import logging
import math
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from microdreamer.bench import generator as G
from microdreamer.bench.generator import (
    FAMILIES,
    DryRunResource,
    FunctionGenerator,
    InstrumentError,
    format_number,
    parse_command,
)
from microdreamer.bench.safety import LimitError, Limits, SafetyGuard

SIM_YAML = Path(__file__).parent / "data" / "instruments" / "generators.yaml"
SIM_RESOURCES = {
    "tektronix_afg3000": "USB0::0x0699::0x0346::SIM01::INSTR",
    "keysight_33500": "USB0::0x0957::0x2C07::SIM02::INSTR",
}

# What set(1, 2.5e6, 10) + output(1, True) + off() sends, after setup, per family.
EXPECTED_RUN = {
    "tektronix_afg3000": [
        "SOURce1:FREQuency:FIXed 2500000",
        "SOURce1:VOLTage:LEVel:IMMediate:AMPLitude 10",
        "SYSTem:ERRor?",
        "OUTPut1:STATe ON",
        "SYSTem:ERRor?",
        "OUTPut1:STATe OFF",
        "OUTPut2:STATe OFF",
        "SYSTem:ERRor?",
    ],
    "keysight_33500": [
        "SOURce1:FREQuency 2500000",
        "SOURce1:VOLTage 10",
        "SYSTem:ERRor?",
        "OUTPut1 ON",
        "SYSTem:ERRor?",
        "OUTPut1 OFF",
        "OUTPut2 OFF",
        "SYSTem:ERRor?",
    ],
}

EXPECTED_SETUP_CH1 = {
    "tektronix_afg3000": [
        "SOURce1:FUNCtion:SHAPe SINusoid",
        "SOURce1:FREQuency:MODE FIXed",
        "SOURce1:BURSt:STATe OFF",
        "SOURce1:AM:STATe OFF",
        "SOURce1:FM:STATe OFF",
        "SOURce1:PM:STATe OFF",
        "SOURce1:FSKey:STATe OFF",
        "SOURce1:VOLTage:UNIT VPP",
    ],
    "keysight_33500": [
        "SOURce1:FUNCtion SINusoid",
        "SOURce1:BURSt:STATe OFF",
        "SOURce1:SWEep:STATe OFF",
        "SOURce1:AM:STATe OFF",
        "SOURce1:FM:STATe OFF",
        "SOURce1:PM:STATe OFF",
        "SOURce1:FSKey:STATe OFF",
        "SOURce1:SUM:STATe OFF",
        "SOURce1:VOLTage:UNIT VPP",
    ],
}

BOTH = pytest.mark.parametrize("family", sorted(FAMILIES))


def dry(family: str, channels=(1, 2), limits: Limits | None = None, **kw) -> FunctionGenerator:
    """A generator on a DryRunResource, set up, with the setup traffic cleared from the log."""
    gen = FunctionGenerator(DryRunResource(family), family, limits or Limits(),
                            channels=channels, **kw)
    gen.setup()
    gen.resource.log.clear()
    return gen


class FakeResource:
    """A scripted resource: records writes/queries, raises or answers as told."""

    def __init__(self, family: str, errors=(), fail_writes=(), fail_queries=(),
                 exc: BaseException | None = None) -> None:
        self.family = FAMILIES[family]
        self.errors = list(errors)
        self.fail_writes = set(fail_writes)
        self.fail_queries = set(fail_queries)
        self.exc = exc
        self.log: list[str] = []
        self.timeout = 2000
        self.resource_name = "USB0::FAKE::INSTR"
        self.closed = False
        self.cleared = 0

    def _maybe_fail(self, command: str, failing: set[str]) -> None:
        if command in failing:
            raise self.exc if self.exc is not None else OSError("I/O failed")

    def write(self, command: str) -> int:
        self.log.append(command)
        self._maybe_fail(command, self.fail_writes)
        return len(command)

    def query(self, command: str) -> str:
        self.log.append(command)
        self._maybe_fail(command, self.fail_queries)
        if command == self.family.error_query:
            return self.errors.pop(0) if self.errors else self.family.no_error_reply
        if command == self.family.idn_query:
            return self.family.example_idn
        return "0"

    def clear(self) -> None:
        self.cleared += 1

    def close(self) -> None:
        self.closed = True


def visa_timeout():
    pyvisa = pytest.importorskip("pyvisa")
    return pyvisa.errors.VisaIOError(pyvisa.constants.StatusCode.error_timeout)


@pytest.fixture
def sim_lib(tmp_path: Path) -> str:
    """A private copy of the simulated instruments (pyvisa-sim keeps state per file)."""
    pytest.importorskip("pyvisa_sim")
    path = tmp_path / "generators.yaml"
    shutil.copy(SIM_YAML, path)
    return f"{path}@sim"


# ---------------------------------------------------------------------- pyvisa-sim
@BOTH
def test_pyvisa_sim_round_trip(family, sim_lib):
    gen = FunctionGenerator.open(SIM_RESOURCES[family], family, Limits(), channels=(1, 2),
                                 visa_library=sim_lib)
    assert gen.idn() == {"tektronix_afg3000": "TEKTRONIX,AFG3102,SIM01,SCPI:99.0 FV:3.1.1",
                         "keysight_33500": "Keysight Technologies,33522B,SIM02,"
                                           "5.02-1.19-2.00-58-00"}[family]
    gen.setup()
    assert not gen.is_on(1) and not gen.is_on(2)
    assert gen.set(1, 2.5e6, 10) == (2_500_000.0, 10.0)
    assert gen.set(2, 2_456_789.125, 6.25) == (2_456_789.125, 6.25)
    assert gen.readback(1) == {"frequency": 2_500_000.0, "vpp": 10.0, "output": False}
    assert gen.readback(2) == {"frequency": 2_456_789.125, "vpp": 6.25, "output": False}
    gen.output(1, True)
    assert gen.is_on(1) and not gen.is_on(2)
    assert gen.readback(1)["output"] is True
    assert gen.readback(2)["output"] is False
    gen.off()
    assert gen.readback(1)["output"] is False
    assert not gen.is_on(1)
    gen.close()


@BOTH
def test_pyvisa_sim_instrument_error_is_raised_with_its_text(family, sim_lib):
    # 24 Vpp is inside these limits but beyond the simulated 20 Vpp: the sim queues an error.
    gen = FunctionGenerator.open(SIM_RESOURCES[family], family, Limits(vpp=(0.0, 25.0)),
                                 visa_library=sim_lib)
    gen.setup()
    with pytest.raises(InstrumentError) as info:
        gen.set(1, 2.5e6, 24)
    msg = str(info.value)
    assert '-100,"Command error"' in msg
    assert "SIM0" in msg  # the resource
    assert "24" in msg  # the command that caused it
    with pytest.raises(InstrumentError, match="set\\(1, freq_hz, vpp\\) first"):
        gen.output(1, True)  # the failed set() left nothing known: refuse to switch on
    gen.close()


def test_open_unknown_resource_lists_the_available_ones(sim_lib):
    with pytest.raises(InstrumentError) as info:
        FunctionGenerator.open("not-a-resource", "keysight_33500", Limits(),
                               visa_library=sim_lib)
    msg = str(info.value)
    assert "not-a-resource" in msg
    assert "list_resources()" in msg
    assert "USB0::0x0957::0x2C07::SIM02::0::INSTR" in msg
    assert "generator.resource" in msg


def test_open_resource_not_found_as_real_visa_reports_it(monkeypatch):
    pyvisa = pytest.importorskip("pyvisa")

    class RM:
        def __init__(self, *args):
            pass

        def open_resource(self, name, **kwargs):
            raise pyvisa.errors.VisaIOError(pyvisa.constants.StatusCode.error_resource_not_found)

        def list_resources(self):
            return ("USB0::0x0699::0x0346::C011111::INSTR",)

    monkeypatch.setattr(pyvisa, "ResourceManager", RM)
    with pytest.raises(InstrumentError) as info:
        FunctionGenerator.open("USB0::0x0699::0x0346::WRONG::INSTR", "tektronix_afg3000",
                               Limits())
    msg = str(info.value)
    assert "USB0::0x0699::0x0346::WRONG::INSTR" in msg
    assert "VI_ERROR_RSRC_NFOUND" in msg
    assert "USB0::0x0699::0x0346::C011111::INSTR" in msg


def test_open_without_pyvisa_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyvisa", None)
    with pytest.raises(InstrumentError) as info:
        FunctionGenerator.open("USB0::1::2::3::INSTR", "keysight_33500", Limits())
    assert "pip install 'microdreamer[bench]'" in str(info.value)
    assert "USB0::1::2::3::INSTR" in str(info.value)
    # dry runs need no pyvisa
    gen = FunctionGenerator.open("USB0::1::2::3::INSTR", "keysight_33500", Limits(),
                                 dry_run=True)
    assert isinstance(gen.resource, DryRunResource)


def test_module_imports_without_pyvisa():
    code = ("import sys; sys.modules['pyvisa'] = None; "
            "import microdreamer.bench.generator as g; print(sorted(g.FAMILIES))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True)
    assert out.stdout.strip() == "['keysight_33500', 'tektronix_afg3000']"


# ---------------------------------------------------------------------- exact SCPI
@BOTH
def test_exact_commands_of_set_output_off(family):
    gen = dry(family)
    assert gen.set(1, 2.5e6, 10) == (2_500_000.0, 10.0)
    gen.output(1, True)
    gen.off()
    assert gen.resource.log == EXPECTED_RUN[family]
    assert not gen.is_on(1) and not gen.is_on(2)


@BOTH
def test_exact_setup_commands(family):
    cs = FAMILIES[family]
    gen = FunctionGenerator(DryRunResource(family), family, Limits(), channels=(1, 2))
    assert gen.is_on(1)  # unknown before setup: "may be on"
    gen.setup()
    off = [cs.output_off.format(ch=1), cs.output_off.format(ch=2)]
    ch2 = [c.replace("SOURce1:", "SOURce2:") for c in EXPECTED_SETUP_CH1[family]]
    assert gen.resource.log == (["*CLS"] + off + EXPECTED_SETUP_CH1[family] + ch2
                                + ["SYSTem:ERRor?"])
    assert not gen.is_on(1) and not gen.is_on(2)


@BOTH
def test_clamped_to_the_limits(family):
    gen = dry(family, channels=(1,))
    assert gen.set(1, 5e6, 20) == (2_900_000.0, 14.0)
    assert gen.resource.log[:2] == [FAMILIES[family].frequency.format(ch=1, value="2900000"),
                                    FAMILIES[family].amplitude.format(ch=1, value="14")]
    gen.resource.log.clear()
    assert gen.set(1, 1e3, 3.5) == (2_100_000.0, 3.5)
    assert gen.resource.log[0] == FAMILIES[family].frequency.format(ch=1, value="2100000")


@pytest.mark.parametrize("freq, vpp", [(math.nan, 10.0), (2.5e6, math.inf),
                                       (-math.inf, 5.0), (2.5e6, math.nan)])
def test_non_finite_raises_and_sends_nothing(freq, vpp):
    gen = dry("tektronix_afg3000")
    with pytest.raises(LimitError):
        gen.set(1, freq, vpp)
    assert gen.resource.log == []


def test_redundant_values_are_not_resent():
    gen = dry("keysight_33500", channels=(1,))
    gen.set(1, 2.5e6, 10)
    gen.resource.log.clear()
    assert gen.set(1, 2.5e6, 10.00001) == (2_500_000.0, 10.0)  # same after rounding
    assert gen.resource.log == []
    gen.set(1, 2.5e6, 8)
    assert gen.resource.log == ["SOURce1:VOLTage 8", "SYSTem:ERRor?"]
    gen.resource.log.clear()
    gen.setup()  # clears the cache
    gen.resource.log.clear()
    gen.set(1, 2.5e6, 8)
    assert gen.resource.log == ["SOURce1:FREQuency 2500000", "SOURce1:VOLTage 8",
                                "SYSTem:ERRor?"]


def test_cache_cleared_after_an_error():
    fake = FakeResource("keysight_33500", errors=['-222,"Data out of range"'])
    gen = FunctionGenerator(fake, "keysight_33500", Limits(), channels=(1,))
    with pytest.raises(InstrumentError):
        gen.set(1, 2.5e6, 10)
    fake.log.clear()
    gen.set(1, 2.5e6, 10)
    assert fake.log == ["SOURce1:FREQuency 2500000", "SOURce1:VOLTage 10", "SYSTem:ERRor?"]


def test_number_format_is_exact_and_inside_the_limits():
    assert format_number(2.5e6, 3, 0, 3e6) == "2500000"
    assert format_number(2_456_789.125, 3, 0, 3e6) == "2456789.125"
    assert format_number(2_456_789.1234, 3, 0, 3e6) == "2456789.123"
    assert format_number(6.25, 4, 0, 14) == "6.25"
    assert format_number(1e-5, 4, 0, 14) == "0"
    assert format_number(14.00004, 4, 0, 14.00004) == "14"  # never rounded past the limit
    assert format_number(2_000_000.0005, 3, 2_000_000.0005, 3e6) == "2000000.001"


def test_zero_vpp_means_off():
    gen = dry("tektronix_afg3000", channels=(1,))
    gen.set(1, 2.5e6, 10)
    gen.output(1, True)
    gen.resource.log.clear()
    assert gen.set(1, 2.5e6, 0) == (2_500_000.0, 0.0)
    assert gen.resource.log == ["OUTPut1:STATe OFF", "SYSTem:ERRor?"]  # no "AMPLitude 0"
    assert not gen.is_on(1)
    gen.resource.log.clear()
    gen.output(1, True)  # 0 Vpp requested: stays off
    assert gen.resource.log == [] and not gen.is_on(1)
    gen.set(1, 2.5e6, 10)
    gen.output(1, True)
    assert gen.resource.log == ["SOURce1:VOLTage:LEVel:IMMediate:AMPLitude 10",
                                "SYSTem:ERRor?", "OUTPut1:STATe ON", "SYSTem:ERRor?"]


def test_output_on_before_set_is_refused():
    gen = dry("keysight_33500", channels=(1,))
    with pytest.raises(InstrumentError, match="refusing to switch channel 1 on"):
        gen.output(1, True)
    assert gen.resource.log == []
    gen.output(1, False)  # off is always allowed
    assert gen.resource.log == ["OUTPut1 OFF", "SYSTem:ERRor?"]


def test_check_errors_off_sends_no_error_queries():
    gen = dry("keysight_33500", channels=(1,), check_errors=False)
    gen.set(1, 2.5e6, 10)
    gen.output(1, True)
    assert gen.resource.log == ["SOURce1:FREQuency 2500000", "SOURce1:VOLTage 10",
                                "OUTPut1 ON"]


# ---------------------------------------------------------------------- errors
def test_instrument_error_holds_the_error_text():
    fake = FakeResource("tektronix_afg3000",
                        errors=['-222,"Data out of range"', '-221,"Settings conflict"'])
    gen = FunctionGenerator(fake, "tektronix_afg3000", Limits(), channels=(1,))
    with pytest.raises(InstrumentError) as info:
        gen.set(1, 2.5e6, 10)
    msg = str(info.value)
    assert msg.startswith("generator USB0::FAKE::INSTR reported "
                          '-222,"Data out of range"; -221,"Settings conflict"')
    assert "SOURce1:VOLTage:LEVel:IMMediate:AMPLitude 10" in msg
    assert fake.log.count("SYSTem:ERRor?") == 3  # read until the no-error reply


def test_error_queue_reads_are_bounded():
    fake = FakeResource("keysight_33500", errors=['-100,"Command error"'] * 100)
    gen = FunctionGenerator(fake, "keysight_33500", Limits())
    with pytest.raises(InstrumentError, match="still not empty after 16 reads"):
        gen.check_errors()
    assert fake.log.count("SYSTem:ERRor?") == 16


def test_timeout_names_the_command():
    fake = FakeResource("keysight_33500", fail_queries={"SYSTem:ERRor?"}, exc=visa_timeout())
    gen = FunctionGenerator(fake, "keysight_33500", Limits(), channels=(1,))
    with pytest.raises(InstrumentError) as info:
        gen.set(1, 2.5e6, 10)
    msg = str(info.value)
    assert msg.startswith("generator USB0::FAKE::INSTR: no answer to 'SYSTem:ERRor?' "
                          "within 2000 ms")
    assert "generator.resource in the bench YAML" in msg
    assert fake.cleared == 1  # stale replies flushed
    assert isinstance(info.value.__cause__, Exception)


def test_builtin_timeout_error_is_a_timeout_too():
    fake = FakeResource("keysight_33500", fail_writes={"OUTPut1 OFF"},
                        exc=TimeoutError("VI_ERROR_TMO"))
    gen = FunctionGenerator(fake, "keysight_33500", Limits(), channels=(1,))
    with pytest.raises(InstrumentError, match="no answer to 'OUTPut1 OFF' within 2000 ms"):
        gen.output(1, False)
    assert gen.is_on(1)  # unknown after the failure: "may be on"


def test_any_resource_exception_becomes_instrument_error():
    fake = FakeResource("tektronix_afg3000", fail_writes={"*CLS"}, exc=OSError("USB gone"))
    gen = FunctionGenerator(fake, "tektronix_afg3000", Limits())
    with pytest.raises(InstrumentError, match="'\\*CLS' failed: OSError: USB gone"):
        gen.setup()


def test_off_tries_every_channel_even_when_the_first_fails():
    fake = FakeResource("tektronix_afg3000", fail_writes={"OUTPut1:STATe OFF"},
                        exc=visa_timeout())
    gen = FunctionGenerator(fake, "tektronix_afg3000", Limits(), channels=(1, 2))
    with pytest.raises(InstrumentError, match="no answer to 'OUTPut1:STATe OFF'"):
        gen.off()
    assert fake.log == ["OUTPut1:STATe OFF", "OUTPut2:STATe OFF"]
    assert gen.is_on(1) and not gen.is_on(2)


def test_outputs_off_after_an_exception_inside_the_safety_guard():
    gen = dry("keysight_33500")
    with pytest.raises(RuntimeError, match="policy crashed"), \
            SafetyGuard(gen.off, watchdog_s=None) as guard:
        gen.set(1, 2.5e6, 10)
        gen.output(1, True)
        assert gen.is_on(1)
        raise RuntimeError("policy crashed")
    assert not gen.is_on(1) and not gen.is_on(2)
    assert gen.resource.log[-3:] == ["OUTPut1 OFF", "OUTPut2 OFF", "SYSTem:ERRor?"]
    assert guard.trips[0] == "exception: RuntimeError: policy crashed"


def test_close_switches_off_then_closes_even_if_off_fails():
    fake = FakeResource("keysight_33500", fail_writes={"OUTPut1 OFF"})
    gen = FunctionGenerator(fake, "keysight_33500", Limits(), channels=(1, 2))
    gen.close()
    assert fake.log == ["OUTPut1 OFF", "OUTPut2 OFF"]
    assert fake.closed


# ---------------------------------------------------------------------- identity, config
def test_idn_mismatch_message():
    res = DryRunResource("tektronix_afg3000", idn="Keysight Technologies,33522B,MY1,1.0")
    gen = FunctionGenerator(res, "tektronix_afg3000", Limits())
    with pytest.raises(InstrumentError) as info:
        gen.idn()
    msg = str(info.value)
    assert "'Keysight Technologies,33522B,MY1,1.0'" in msg
    assert "not a tektronix_afg3000" in msg
    assert "generator.family" in msg and "keysight_33500" in msg


@BOTH
def test_idn_matches_the_family(family):
    gen = FunctionGenerator(DryRunResource(family), family, Limits())
    assert gen.idn() == FAMILIES[family].example_idn
    other = next(f for f in FAMILIES if f != family)
    with pytest.raises(InstrumentError):
        FunctionGenerator(DryRunResource(other), family, Limits()).idn()


def test_unknown_family_message():
    with pytest.raises(ValueError) as info:
        FunctionGenerator(DryRunResource(), "rigol_dg1000", Limits())
    msg = str(info.value)
    assert "'rigol_dg1000'" in msg
    assert "keysight_33500, tektronix_afg3000" in msg


@pytest.mark.parametrize("channels", [(3,), (0,), (1, 1), ()])
def test_bad_channel_configuration(channels):
    with pytest.raises(ValueError):
        FunctionGenerator(DryRunResource(), "tektronix_afg3000", Limits(), channels=channels)


def test_channel_outside_the_configured_ones():
    gen = dry("tektronix_afg3000", channels=(1,))
    with pytest.raises(ValueError, match="channel 2 is not configured"):
        gen.set(2, 2.5e6, 10)
    with pytest.raises(ValueError, match="channel 3 is not configured"):
        gen.output(3, True)
    with pytest.raises(ValueError):
        gen.is_on(True)
    assert gen.resource.log == []


def test_a_third_family_is_a_table_entry():
    cs = G.CommandSet(
        name="test_gen", idn_pattern=r"^ACME,FG", channels=1,
        setup=("SOUR{ch}:FUNC SIN",), frequency="SOUR{ch}:FREQ {value}",
        amplitude="SOUR{ch}:VOLT {value}", output_on="OUTP{ch} 1", output_off="OUTP{ch} 0",
        query_frequency="SOUR{ch}:FREQ?", query_amplitude="SOUR{ch}:VOLT?",
        query_output="OUTP{ch}?", no_error=r'^0,"No error"$', no_error_reply='0,"No error"',
        example_idn="ACME,FG1,1,1")
    gen = FunctionGenerator(DryRunResource(cs), cs, Limits())
    gen.setup()
    gen.set(1, 2.5e6, 7.5)
    assert gen.resource.log[-3:] == ["SOUR1:FREQ 2500000", "SOUR1:VOLT 7.5", "SYSTem:ERRor?"]
    assert parse_command(cs, "OUTP1 1") == ("output", 1, True)
    with pytest.raises(ValueError, match="load impedance"):
        G.CommandSet(**{**cs.__dict__, "setup": ("OUTP{ch}:LOAD INF",)})


# ---------------------------------------------------------------------- dry run, decoding
def test_dry_run_logs_every_command(caplog):
    gen = FunctionGenerator.open("USB0::0x0957::0x2C07::MY1::INSTR", "keysight_33500",
                                 Limits(), dry_run=True)
    with caplog.at_level(logging.INFO, logger="microdreamer.bench.generator"):
        gen.idn()
        gen.setup()
        gen.set(1, 2.2e6, 6)
        gen.output(1, True)
        back = gen.readback(1)
        gen.close()
    assert back == {"frequency": 2_200_000.0, "vpp": 6.0, "output": True}
    log = gen.resource.log
    assert log[:4] == ["*IDN?", "*CLS", "OUTPut1 OFF", "SOURce1:FUNCtion SINusoid"]
    assert log[-8:] == ["OUTPut1 ON", "SYSTem:ERRor?", "SOURce1:FREQuency?",
                        "SOURce1:VOLTage?", "OUTPut1?", "SYSTem:ERRor?", "OUTPut1 OFF",
                        "SYSTem:ERRor?"]
    messages = [r.getMessage() for r in caplog.records if r.name == G.__name__]
    assert [m for m in messages if m.startswith("SCPI> ")] == [f"SCPI> {c}" for c in log]
    assert gen.resource.closed


def test_dry_run_answers():
    res = DryRunResource("tektronix_afg3000")
    assert res.query("*IDN?") == FAMILIES["tektronix_afg3000"].example_idn
    assert res.query("SYSTem:ERRor?") == '0,"No error"'
    assert DryRunResource("keysight_33500").query("SYSTem:ERRor?") == '+0,"No error"'
    assert res.query("OUTPut2:STATe?") == "0"
    res.write("SOURce2:FREQuency:FIXed 2456789.125")
    assert float(res.query("SOURce2:FREQuency:FIXed?")) == 2_456_789.125
    with pytest.raises(ValueError):
        res.query("FOO?")


@BOTH
def test_parse_command_round_trips_everything_the_driver_sends(family):
    cs = FAMILIES[family]
    gen = FunctionGenerator(DryRunResource(family), family, Limits(), channels=(1, 2))
    gen.idn()
    gen.setup()
    for ch in (1, 2):
        gen.set(ch, 2_456_789.125, 6.25)
        gen.output(ch, True)
        gen.readback(ch)
        gen.set(ch, 2.5e6, 0)
    gen.off()
    kinds = set()
    for command in gen.resource.log:
        kind, ch, value = parse_command(family, command)
        kinds.add(kind)
        if kind == "frequency":
            assert value == 2_456_789.125 or value == 2_500_000.0
            assert command == cs.frequency.format(ch=ch, value=format_number(value, 3, 0, 1e9))
        elif kind == "amplitude":
            assert (ch, value) in {(1, 6.25), (2, 6.25)}
        elif kind == "output":
            assert command == (cs.output_on if value else cs.output_off).format(ch=ch)
        elif kind == "setup":
            assert command in [t.format(ch=ch) for t in cs.setup]
        elif kind in ("clear", "idn", "error_query"):
            assert ch is None and value is None
        else:
            assert kind.startswith("query_") and ch in (1, 2) and value is None
    assert kinds == {"frequency", "amplitude", "output", "setup", "clear", "idn",
                     "error_query", "query_frequency", "query_amplitude", "query_output"}


@pytest.mark.parametrize("family, command, expected", [
    ("tektronix_afg3000", "SOURce2:FREQuency:FIXed 2456789.125",
     ("frequency", 2, 2_456_789.125)),
    ("tektronix_afg3000", "SOURce1:VOLTage:LEVel:IMMediate:AMPLitude 14",
     ("amplitude", 1, 14.0)),
    ("tektronix_afg3000", "OUTPut2:STATe OFF", ("output", 2, False)),
    ("tektronix_afg3000", "SOURce1:VOLTage:UNIT VPP", ("setup", 1, None)),
    ("tektronix_afg3000", "OUTPut1:STATe?", ("query_output", 1, None)),
    ("tektronix_afg3000", "*CLS", ("clear", None, None)),
    ("keysight_33500", "SOURce1:FREQuency 2100000", ("frequency", 1, 2_100_000.0)),
    ("keysight_33500", "SOURce2:VOLTage 6.5", ("amplitude", 2, 6.5)),
    ("keysight_33500", "OUTPut1 ON", ("output", 1, True)),
    ("keysight_33500", "SOURce2:VOLTage?", ("query_amplitude", 2, None)),
    ("keysight_33500", "SOURce1:FREQuency?", ("query_frequency", 1, None)),
    ("keysight_33500", "SOURce2:SUM:STATe OFF", ("setup", 2, None)),
    ("keysight_33500", "*IDN?", ("idn", None, None)),
    ("keysight_33500", "SYSTem:ERRor?", ("error_query", None, None)),
])
def test_parse_command_examples(family, command, expected):
    assert parse_command(family, command) == expected


@pytest.mark.parametrize("family, command", [
    ("keysight_33500", "SOURce1:FREQuency:FIXed 2500000"),  # the other family's spelling
    ("tektronix_afg3000", "SOURce1:FREQuency 2500000"),
    ("keysight_33500", "SOURce3:VOLTage 1"),                # no channel 3
    ("keysight_33500", "OUTPut1 MAYBE"),
    ("tektronix_afg3000", "SOURce1:VOLTage:LEVel:IMMediate:AMPLitude ten"),
    ("tektronix_afg3000", "OUTPut1:LOAD INF"),
])
def test_parse_command_rejects_what_the_driver_does_not_send(family, command):
    with pytest.raises(ValueError):
        parse_command(family, command)
