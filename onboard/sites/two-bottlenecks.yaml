# Two single-lane bottlenecks in series: the haul road narrows twice, with a
# two-lane passing bay (B1-B2) between the narrows and a long two-lane bypass.
#
#   P -1- D -1- J1 ==3== B1 -1- B2 ==3== J2 -1- L -1- Q
#                \__________ 6 _ J3 _ 6 ________/
name: borrow-pit-two-bottlenecks
scale_m: 1.0
nodes:
  P:  {xy: [0, 0],  role: start}
  D:  {xy: [1, 0],  role: dump, capacity: 1}
  J1: {xy: [2, 0],  role: junction}
  B1: {xy: [5, 0],  role: junction}
  B2: {xy: [6, 0],  role: junction}
  J2: {xy: [9, 0],  role: junction}
  L:  {xy: [10, 0], role: load, capacity: 1}
  Q:  {xy: [11, 0], role: start}
  J3: {xy: [5.5, -5], role: junction}
edges:
  - {from: P,  to: D,  length: 1}
  - {from: D,  to: J1, length: 1}
  - {from: J1, to: B1, length: 3, lanes: 1}
  - {from: B1, to: B2, length: 1}
  - {from: B2, to: J2, length: 3, lanes: 1}
  - {from: J2, to: L,  length: 1}
  - {from: L,  to: Q,  length: 1}
  - {from: J1, to: J3, length: 6}
  - {from: J3, to: J2, length: 6}
task: {target_loads: 6, load_steps: 2, dump_steps: 1, test_step_limit: 200, learn_step_limit: 10000}
trucks:
  - {id: 0, start: P}
  - {id: 1, start: Q}
