# pyvisa-sim description of the two function-generator families that
# microdreamer.bench.generator drives, for tests without hardware:
#   FunctionGenerator.open("USB0::0x0699::0x0346::SIM01::INSTR", "tektronix_afg3000", limits,
#                          visa_library="tests/data/instruments/generators.yaml@sim")
# Only the commands the driver sends are simulated, spelled exactly as it sends them
# (pyvisa-sim matches strings literally). Amplitude limits are those of a 2-channel model
# with its load set to High Z (up to 20 Vpp); an out-of-range value or an unknown command
# queues an SCPI error that SYSTem:ERRor? returns. The simulated output state reads back
# ON/OFF where the real instruments answer 1/0 (the driver accepts both); *CLS does not
# empty the simulated error queue.
spec: "1.1"

devices:
  tektronix_afg3102:
    eom:
      USB INSTR: {q: "\n", r: "\n"}
      TCPIP INSTR: {q: "\n", r: "\n"}
      GPIB INSTR: {q: "\n", r: "\n"}
    error:
      error_queue:
        - q: "SYSTem:ERRor?"
          default: '0,"No error"'
          command_error: '-100,"Command error"'
    dialogues:
      - q: "*IDN?"
        r: "TEKTRONIX,AFG3102,SIM01,SCPI:99.0 FV:3.1.1"
      - q: "*CLS"
    channels:
      source:
        ids: ["1", "2"]
        can_select: True
        dialogues:
          - q: "SOURce{ch_id}:FUNCtion:SHAPe SINusoid"
          - q: "SOURce{ch_id}:FREQuency:MODE FIXed"
          - q: "SOURce{ch_id}:BURSt:STATe OFF"
          - q: "SOURce{ch_id}:AM:STATe OFF"
          - q: "SOURce{ch_id}:FM:STATe OFF"
          - q: "SOURce{ch_id}:PM:STATe OFF"
          - q: "SOURce{ch_id}:FSKey:STATe OFF"
          - q: "SOURce{ch_id}:VOLTage:UNIT VPP"
        properties:
          frequency:
            default: 1000000.0
            getter:
              q: "SOURce{ch_id}:FREQuency:FIXed?"
              r: "{:.12E}"
            setter:
              q: "SOURce{ch_id}:FREQuency:FIXed {:g}"
            specs: {type: float, min: 0.000001, max: 100000000}
          amplitude:
            default: 1.0
            getter:
              q: "SOURce{ch_id}:VOLTage:LEVel:IMMediate:AMPLitude?"
              r: "{:.12E}"
            setter:
              q: "SOURce{ch_id}:VOLTage:LEVel:IMMediate:AMPLitude {:g}"
            specs: {type: float, min: 0.02, max: 20}
          output:
            default: "OFF"
            getter:
              q: "OUTPut{ch_id}:STATe?"
              r: "{}"
            setter:
              q: "OUTPut{ch_id}:STATe {:s}"
            specs: {type: str, valid: ["ON", "OFF"]}

  keysight_33522b:
    eom:
      USB INSTR: {q: "\n", r: "\n"}
      TCPIP INSTR: {q: "\n", r: "\n"}
      GPIB INSTR: {q: "\n", r: "\n"}
    error:
      error_queue:
        - q: "SYSTem:ERRor?"
          default: '+0,"No error"'
          command_error: '-100,"Command error"'
    dialogues:
      - q: "*IDN?"
        r: "Keysight Technologies,33522B,SIM02,5.02-1.19-2.00-58-00"
      - q: "*CLS"
    channels:
      source:
        ids: ["1", "2"]
        can_select: True
        dialogues:
          - q: "SOURce{ch_id}:FUNCtion SINusoid"
          - q: "SOURce{ch_id}:BURSt:STATe OFF"
          - q: "SOURce{ch_id}:SWEep:STATe OFF"
          - q: "SOURce{ch_id}:AM:STATe OFF"
          - q: "SOURce{ch_id}:FM:STATe OFF"
          - q: "SOURce{ch_id}:PM:STATe OFF"
          - q: "SOURce{ch_id}:FSKey:STATe OFF"
          - q: "SOURce{ch_id}:SUM:STATe OFF"
          - q: "SOURce{ch_id}:VOLTage:UNIT VPP"
        properties:
          frequency:
            default: 1000.0
            getter:
              q: "SOURce{ch_id}:FREQuency?"
              r: "{:+.15E}"
            setter:
              q: "SOURce{ch_id}:FREQuency {:g}"
            specs: {type: float, min: 0.000001, max: 30000000}
          amplitude:
            default: 0.1
            getter:
              q: "SOURce{ch_id}:VOLTage?"
              r: "{:+.15E}"
            setter:
              q: "SOURce{ch_id}:VOLTage {:g}"
            specs: {type: float, min: 0.002, max: 20}
          output:
            default: "OFF"
            getter:
              q: "OUTPut{ch_id}?"
              r: "{}"
            setter:
              q: "OUTPut{ch_id} {:s}"
            specs: {type: str, valid: ["ON", "OFF"]}

resources:
  USB0::0x0699::0x0346::SIM01::INSTR:
    device: tektronix_afg3102
  USB0::0x0957::0x2C07::SIM02::INSTR:
    device: keysight_33522b
