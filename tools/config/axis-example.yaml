# /etc/piezod/x.yaml — one axis. Every field is optional; these are the defaults unless noted.
# Full reference: docs/daemon.md.
axis: x
driver: sim                      # an installed driver (piezod_sim: sim; piezod_nidaqmx: nidaqmx)
driver_config: {}                # passed to the driver's open(): see docs/sim.md
profile: lab-plate               # name of a shipped profile or a path
rate_hz: 10000
controller:
  kind: fl                       # fl | pi | open
  lambda_per_s: null             # FL: default 0.5 x rate_hz (lambda*dt = 0.5)
safety:
  slew_v_per_s: 20000
  position_limits_nm: null       # default: the profile's reach, +-10 %
  max_error_nm: 20
  max_error_s: 0.002
  grace_s: 0.01
  max_bad_readings: 5
  stale_ticks: 200
  max_jump_nm: 100
  stream_timeout_s: 0.1
  max_gap_s: 0.1                 # a loop with no tick this long: fault loop_stall (idle: a warning)
supervision:
  loop_dead_s: 1.0               # no tick this long: the loop is killed, the output driven safe
  on_loop_death: stay            # stay (fault; reset starts a new loop) | exit (1: systemd restarts)
realtime:
  clock: realtime
  priority: 80                   # not the default (0): SCHED_FIFO, granted by LimitRTPRIO
  cpu: 1                         # not the default (null): keep the loop off the daemon's core
  lock_memory: true              # not the default (false)
  spin_us: 60
  compiled_tick: true            # every axis's tick in one compiled call (false: the Python loop cores)
zenoh:
  listen: ["tcp/127.0.0.1:7447"] # one port per axis on one host: give the next axis 7448, …
  config_file: null              # see tools/zenoh/ for routers, TLS, ACL
runs_dir: /var/lib/piezod/runs
rerun:
  enabled: true
  min_free_mb: 256               # recording stops (with an event) below this much free disk
  max_total_gb: 20               # retention: the oldest recordings go above this total
  max_age_days: 90               # retention: recordings older than this go
ring_seconds: 10
profiles_dir: null               # the profile store (piezoctl profile): default <runs_dir>/<axis>/profiles
drift:
  factor: 2                      # model_drift when a run's model error exceeds this x the profile's fit RMSE
