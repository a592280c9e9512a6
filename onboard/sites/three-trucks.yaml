# Three trucks on a widened pit: one excavator, one fill area, a single-lane
# haul road and a two-lane loop, with a third truck parked off the loop.
#
#   P0 -1- D -1- J1 ==4== J2 -1- L -1- P1
#                 \_4_ J3 _4_/
#                      |2
#                      P2
name: borrow-pit-three-trucks
scale_m: 1.0
nodes:
  P0: {xy: [0, 0],  role: start}
  D:  {xy: [1, 0],  role: dump, capacity: 1}
  J1: {xy: [2, 0],  role: junction}
  J2: {xy: [6, 0],  role: junction}
  L:  {xy: [7, 0],  role: load, capacity: 1}
  P1: {xy: [8, 0],  role: start}
  J3: {xy: [4, -3], role: junction}
  P2: {xy: [4, -5], role: start}
edges:
  - {from: P0, to: D,  length: 1}
  - {from: D,  to: J1, length: 1}
  - {from: J1, to: J2, length: 4, lanes: 1}
  - {from: J2, to: L,  length: 1}
  - {from: L,  to: P1, length: 1}
  - {from: J1, to: J3, length: 4}
  - {from: J3, to: J2, length: 4}
  - {from: J3, to: P2, length: 2}
task: {target_loads: 9, load_steps: 2, dump_steps: 1, test_step_limit: 200, learn_step_limit: 10000}
trucks:
  - {id: 0, start: P0}
  - {id: 1, start: P1}
  - {id: 2, start: P2}
