"""The fixed-rate loop: clocks, the tick, the safety clamp, the sample ring, lockstep runs."""
