# /etc/piezod/x.yaml for a real rig: an NI X-series multifunction DAQ (e.g. PCIe-6363 / USB-6363)
# between the piezo amplifier (or function generator with amplitude modulation input) and the
# MSN-400's displacement decoder output. Wiring and scales: docs/nidaqmx.md.
# Install first: pip install 'piezod[nidaqmx]' and NI-DAQmx from ni.com.
axis: x
driver: nidaqmx
driver_config:
  device: Dev1                 # as NI MAX names it
  ao_channel: ao0              # AO0 (pin 22) → amplifier amplitude input
  ai_channel: ai0              # AI0+/AI0- (pins 68/34) ← vibrometer displacement output, differential
  ai_terminal: diff
  ao_scale: 1.0                # AO volts per command volt (1: the amplifier's input is the command)
  ao_offset_v: 0.0
  ao_limits_v: [-10.0, 10.0]   # programmed into the AO task: the card itself refuses beyond
  ai_limits_v: [-10.0, 10.0]
  nm_per_v: 100.0              # the decoder's output scale: set to the range selected on the MSN-400
  voltage_range_v: [-10.0, 10.0]
  safe_voltage_v: 0.0
  rate_hz: 10000.0             # the AI sample clock that paces the loop
  timing: hw_single_point      # on_demand for devices without hardware-timed single point
  sensor_delay_s: 2.0e-5       # the decoder's latency, for the controller's compensation
  watchdog:                    # the DAQ drives the safe output itself when the loop stops petting it
    enabled: auto              # X Series: NI's timer guards DIO/PFI lines only, so auto runs without one
    timeout_s: 0.1             # (and says so); on a cDAQ-9185/9189 with an AO module auto arms it
profile: /etc/piezod/x-identified.yaml   # from piezocal collect + identify on this rig
rate_hz: 10000                 # equal to driver_config.rate_hz: the DAQ clock paces the loop
realtime:
  clock: driver                # wait_tick(): the loop runs on the DAQ's sample clock
  priority: 80
  cpu: 1
  lock_memory: true
safety:
  max_error_nm: 20
  position_limits_nm: [-150, 150]
