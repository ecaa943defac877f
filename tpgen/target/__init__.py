"""The target: firmware build, instruction counts, processor-in-the-loop."""
