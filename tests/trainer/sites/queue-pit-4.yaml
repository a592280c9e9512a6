# A small hard pit for learning tests: four trucks, two excavators with slow
# (5-step) loading, one fill area. The near excavator L1 is 3 from the fill
# area, the far one L2 is 5: every truck's shortest path leads to L1, where
# four trucks queue; the optimum sends one truck to L2.
#
#   S0 -1- D -2- J -1- L1
#          S1 -1-/|\-3- L2
#          S2 -2-/
#   S3 -2- D
name: queue-pit-4
nodes:
  D:  {xy: [0, 0], role: dump}
  J:  {xy: [2, 0], role: junction}
  L1: {xy: [3, 0], role: load}
  L2: {xy: [2, -3], role: load}
  S0: {xy: [-1, 1], role: start}
  S1: {xy: [2, 1], role: start}
  S2: {xy: [1, -2], role: start}
  S3: {xy: [-1, -1], role: start}
edges:
  - {from: S0, to: D, length: 1}
  - {from: S1, to: J, length: 1}
  - {from: S2, to: J, length: 2}
  - {from: S3, to: D, length: 2}
  - {from: D, to: J, length: 2}
  - {from: J, to: L1, length: 1}
  - {from: J, to: L2, length: 3}
task: {target_loads: 8, load_steps: 5, dump_steps: 1, test_step_limit: 200, learn_step_limit: 10000}
trucks:
  - {id: 0, start: S0}
  - {id: 1, start: S1}
  - {id: 2, start: S2}
  - {id: 3, start: S3}
