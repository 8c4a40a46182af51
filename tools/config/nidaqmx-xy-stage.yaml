# /etc/piezod/xy.yaml: an XY stage on one NI multifunction DAQ (e.g. PCIe/USB-6363). Both axes share
# the device's tasks: one AI task (ai0, ai1) and one AO task (ao0, ao1), one read and one write per
# tick for the two (docs/nidaqmx.md#a-stage-on-one-device). Wiring and scales: docs/nidaqmx.md.
# Install first: pip install 'piezod[nidaqmx]' and NI-DAQmx from ni.com.
stage: xy
driver: nidaqmx
axes:                          # an axis's driver_config is the whole of it: the shared settings repeated
  x:
    driver_config:
      device: Dev1             # as NI MAX names it: both axes on it
      ao_channel: ao0          # AO0 → the x amplifier
      ai_channel: ai0          # AI0+/AI0- ← the x decoder, differential
      nm_per_v: 100.0          # the decoder's output scale: the range selected on the MSN-400
      rate_hz: 10000.0         # one sample clock for the device: every axis of it the same
      timing: hw_single_point  # (so are timing, timeout_s and watchdog)
      sensor_delay_s: 2.0e-5
      watchdog: {enabled: auto, timeout_s: 0.1}
    profile: /etc/piezod/x-identified.yaml
  y:
    driver_config:
      device: Dev1
      ao_channel: ao1          # AO1 → the y amplifier
      ai_channel: ai1          # AI1+/AI1- ← the y decoder
      nm_per_v: 100.0
      rate_hz: 10000.0
      timing: hw_single_point
      sensor_delay_s: 2.0e-5
      watchdog: {enabled: auto, timeout_s: 0.1}
    profile: /etc/piezod/y-identified.yaml
rate_hz: 10000                 # equal to driver_config.rate_hz: the DAQ clock paces the loop
realtime:
  clock: driver
  priority: 80
  cpu: 1
  lock_memory: true
safety:
  max_error_nm: 20
  position_limits_nm: [-150, 150]
