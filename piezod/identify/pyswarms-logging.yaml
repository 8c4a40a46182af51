# The logging configuration pyswarms' Reporter loads while piezod builds an optimizer
# (piezod.identify.pso points $LOG_CFG here). Without it, pyswarms 1.3 applies its default: a
# StreamHandler and a RotatingFileHandler on ./report.log attached to the root logger, on every
# optimizer. Incremental: it only sets pyswarms' level, and no handler is made, closed or written.
version: 1
incremental: true
loggers:
  pyswarms: {level: WARNING}
