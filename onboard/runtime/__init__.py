"""The truck's process and its timing: the loop (``python -m onboard.runtime``), its options, its
measurements of itself, pacing and real-time scheduling, and the truck's logic it runs."""
