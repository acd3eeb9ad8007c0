# A bench like the paper's: one Tektronix AFG3000 output switched between 8 PZTs by the
# Arduino relay board (bench/arduino/pzt_switch), a microscope camera read through OpenCV,
# the chip segmented from the first frame. Copy this file, fill in the resource, the port
# and the ROI, then: microdreamer bench check my_bench.yaml
camera:
  source: 0                 # OpenCV device index, a video file, an image folder or a URL
  roi: [544, 124, 831, 831] # x, y, w, h of the chip in the camera frame (px)
  fps: 33
  timeout_s: 2.0
  um_per_px: 1.0            # micrometres per camera px (after the ROI)
generators:
  - family: tektronix_afg3000      # or keysight_33500
    resource: "USB0::0x0699::0x0346::C012345::INSTR"
    timeout_ms: 2000
    channels: [1]
switch:
  kind: relay
  port: /dev/ttyACM0        # COM3 on Windows
  baudrate: 115200
  generator_channel: 1
limits:                     # every command is clamped into these
  freq_hz: [2.1e6, 2.9e6]
  vpp: [0, 14]
  n_pzt: 8
safety:
  watchdog_s: 2.0           # outputs off when no command came for this long
  lost_frames: 30           # outputs off and the episode ends after this many lost frames
env:
  layout: segment           # or the layout.npz that `microdreamer segment` wrote
  frame_skip: 4
  max_steps: 400
  action_type: discrete
  drive_vpp: 10.0
  drive_freq_hz: 2.5e6
  vpp_rule: {offset: 0.0, vpp_min: 6.0, vpp_max: 14.0}   # the lab's Vpp from cluster size
  reset: planner            # drive back to the nearest start between episodes
  area_threshold: 40
twin:                       # what --twin simulates: the lab's vascular chip
  layout: vascular
  physics: bench
  px_per_mask_px: 3.0
dry_run: false              # true: log the SCPI and serial bytes instead of sending them
