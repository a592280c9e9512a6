# Queueing at the excavator, two excavators: three trucks, slow loading (6 steps), one fill area D.
# The near excavator L1 sits just past a single-lane road D==J (2 long); the far one, L2, at the end of
# a single-lane dead-end spur J==L2 (6 long).
#
#   S0 -1-\
#   S1 -1- D ==2== J -1- L1
#   S2 -1-/        ||
#                  6
#                  ||
#                  L2
#
# Why it is hard: a rule sends the trucks to the excavator they reach first, so they bunch in L1's queue
# and then meet head-on on the single lane back to D (the queue-aware rule, weighing the long spur to L2
# against that queue, shuts trucks in on the single lanes and does not finish). The optimum keeps one
# truck at a time on the spur to L2 and the other two taking turns at L1, staggered so that a loaded
# truck is on D==J only when no empty one is, and parks a truck that has dumped off the way at a start.
name: queue-3
scale_m: 1.0
nodes:
  D:  {xy: [0, 0],  role: dump, capacity: 1}
  J:  {xy: [2, 0],  role: junction}
  L1: {xy: [3, 0],  role: load, capacity: 1}
  L2: {xy: [2, -6], role: load, capacity: 1}
  S0: {xy: [-1, -1], role: start}
  S1: {xy: [-1, 0],  role: start}
  S2: {xy: [-1, 1],  role: start}
edges:
  - {from: D,  to: J,  length: 2, lanes: 1}
  - {from: J,  to: L1, length: 1}
  - {from: J,  to: L2, length: 6, lanes: 1}
  - {from: S0, to: D,  length: 1}
  - {from: S1, to: D,  length: 1}
  - {from: S2, to: D,  length: 1}
task: {target_loads: 9, load_steps: 6, dump_steps: 1, test_step_limit: 200, learn_step_limit: 10000}
trucks:
  - {id: 0, start: S0}
  - {id: 1, start: S1}
  - {id: 2, start: S2}
