"""Entry points: thin layers that parse, call the core, and print. Exit codes: 0 ok, 1 the
check or verdict failed, 2 bad input."""

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2
