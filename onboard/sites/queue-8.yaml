# A large pit with queues: eight trucks, two excavators (L1 near, L2 far), two fill areas (D1, D2) and
# three single-lane roads: D1==J and D2==J from the fill areas to the pit junction J, and the dead-end
# spur J==L2 (6 long) to the far excavator. Loading is slow (4 steps).
#
#   S0..S3 -1- D1 ==2==\
#                       J -1- L1
#   S4..S7 -1- D2 ==2==/ ||
#                        6
#                        ||
#                        L2
#
# Why it is hard: eight trucks for two slow excavators, so queues form whatever they do, and every
# truck crosses a single lane both ways on every cycle. A rule sends each truck to the excavator it
# reaches first and yields at the lane ends as trucks meet there, so loaded and empty trucks bunch and
# block each other at J; a plan for the whole fleet spaces them so that each lane carries one
# direction at a time and the spur to L2 one truck at a time.
name: queue-8
scale_m: 1.0
nodes:
  D1: {xy: [0, 1],     role: dump, capacity: 1}
  D2: {xy: [0, -1],    role: dump, capacity: 1}
  J:  {xy: [2, 0],     role: junction}
  L1: {xy: [3, 0],     role: load, capacity: 1}
  L2: {xy: [2, -6],    role: load, capacity: 1}
  S0: {xy: [-1, 4], role: start}
  S1: {xy: [-1, 3], role: start}
  S2: {xy: [-1, 2], role: start}
  S3: {xy: [-1, 1], role: start}
  S4: {xy: [-1, -1], role: start}
  S5: {xy: [-1, -2], role: start}
  S6: {xy: [-1, -3], role: start}
  S7: {xy: [-1, -4], role: start}
edges:
  - {from: D1, to: J,  length: 2, lanes: 1}
  - {from: D2, to: J,  length: 2, lanes: 1}
  - {from: J,  to: L1, length: 1}
  - {from: J,  to: L2, length: 6, lanes: 1}
  - {from: S0, to: D1, length: 1}
  - {from: S1, to: D1, length: 1}
  - {from: S2, to: D1, length: 1}
  - {from: S3, to: D1, length: 1}
  - {from: S4, to: D2, length: 1}
  - {from: S5, to: D2, length: 1}
  - {from: S6, to: D2, length: 1}
  - {from: S7, to: D2, length: 1}
task: {target_loads: 16, load_steps: 4, dump_steps: 1, test_step_limit: 200, learn_step_limit: 10000}
trucks:
  - {id: 0, start: S0}
  - {id: 1, start: S1}
  - {id: 2, start: S2}
  - {id: 3, start: S3}
  - {id: 4, start: S4}
  - {id: 5, start: S5}
  - {id: 6, start: S6}
  - {id: 7, start: S7}
