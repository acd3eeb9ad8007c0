# One generator channel per PZT: four 2-channel Keysight 33500B generators drive the 8
# PZTs directly (no relay board). channel_map: PZT -> [generator index, channel].
camera:
  source: 0
  fps: 33
generators:
  - {family: keysight_33500, resource: "USB0::0x0957::0x2C07::MY00000001::INSTR", channels: [1, 2]}
  - {family: keysight_33500, resource: "USB0::0x0957::0x2C07::MY00000002::INSTR", channels: [1, 2]}
  - {family: keysight_33500, resource: "USB0::0x0957::0x2C07::MY00000003::INSTR", channels: [1, 2]}
  - {family: keysight_33500, resource: "USB0::0x0957::0x2C07::MY00000004::INSTR", channels: [1, 2]}
switch:
  kind: channels
  channel_map: {1: [0, 1], 2: [0, 2], 3: [1, 1], 4: [1, 2], 5: [2, 1], 6: [2, 2], 7: [3, 1], 8: [3, 2]}
limits:
  freq_hz: [2.1e6, 2.9e6]
  vpp: [0, 14]
env:
  layout: segment
  drive_vpp: 10.0
twin:
  layout: maze
  layout_kwargs: {cells: 2}
