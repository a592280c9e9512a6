# Queueing at the excavator, two excavators, four trucks: queue-3's pit with a fourth truck and 12 loads.
# Slow loading (6 steps); the near excavator L1 just past a single-lane road D==J (2 long), the far
# one, L2, at the end of a single-lane dead-end spur J==L2 (6 long).
#
#   S0..S3 -1- D ==2== J -1- L1
#                      ||
#                      6
#                      ||
#                      L2
#
# Why it is hard: four trucks for two slow excavators, so a queue forms whatever they do; a rule joins
# the queue it reaches first, and the trucks leaving it loaded meet the ones arriving empty on the
# single lane D==J, or shut each other in on the spur to L2.
name: queue-4
scale_m: 1.0
nodes:
  D:  {xy: [0, 0],  role: dump, capacity: 1}
  J:  {xy: [2, 0],  role: junction}
  L1: {xy: [3, 0],  role: load, capacity: 1}
  L2: {xy: [2, -6], role: load, capacity: 1}
  S0: {xy: [-1, -1], role: start}
  S1: {xy: [-1, 0],  role: start}
  S2: {xy: [-1, 1],  role: start}
  S3: {xy: [-1, 2],  role: start}
edges:
  - {from: D,  to: J,  length: 2, lanes: 1}
  - {from: J,  to: L1, length: 1}
  - {from: J,  to: L2, length: 6, lanes: 1}
  - {from: S0, to: D,  length: 1}
  - {from: S1, to: D,  length: 1}
  - {from: S2, to: D,  length: 1}
  - {from: S3, to: D,  length: 1}
task: {target_loads: 12, load_steps: 6, dump_steps: 1, test_step_limit: 200, learn_step_limit: 10000}
trucks:
  - {id: 0, start: S0}
  - {id: 1, start: S1}
  - {id: 2, start: S2}
  - {id: 3, start: S3}
