"""The decision, once per decision step: the Decider and what passes between it and the Controller."""
