# The digital twin of the default run's chip: the 2x2 maze of configs/default.yaml with
# the calibrated bench physics, seen through a simulated microscope camera. The env
# settings are those the default run trains with in simulation (Maze-v0, cells 2,
# 60-step episodes, frame skip 4, discrete PZT actions at 6 Vpp, 2.5 MHz), so its policy
# runs here unchanged:
#   microdreamer bench run runs/maze-v0-... --config twin_maze --twin
# The instrument sections are those of the paper's bench (one AFG3000 output switched by
# the relay board); with --twin the same drivers talk to the twin instead.
camera:
  source: 0
  fps: 33
  timeout_s: 2.0
generators:
  - family: tektronix_afg3000
    resource: ""            # your AFG's VISA resource, e.g. USB0::0x0699::0x0346::C012345::INSTR
switch:
  kind: relay
  port: ""                  # the relay board, e.g. /dev/ttyACM0
limits:
  freq_hz: [2.1e6, 2.9e6]
  vpp: [0, 14]
safety:
  watchdog_s: 2.0
  lost_frames: 30
env:
  layout: maze
  layout_kwargs: {cells: 2}
  frame_skip: 4
  max_steps: 60
  action_type: discrete
  drive_vpp: 6.0
  drive_freq_hz: 2.5e6
  target_radius_um: 20.0
  reset: operator           # the twin's operator puts the swarm back at a start
  area_threshold: 40
twin:
  physics: bench
  px_per_mask_px: 3.0
  realtime: false
