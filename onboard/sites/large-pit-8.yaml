# A large pit: eight trucks, two excavators (L1, L2), two fill areas (D1, D2) and three single-lane roads:
# the two straight haul roads J1==J2 and J3==J4 and the cross-cut J1==J3 between the fill areas; the
# two-lane roads round the middle junction M are longer.
#
#   P1 -1- D1 -1- J1 ====4==== J2 -1- L1 -1- Q1
#                 ||  \_3_ M _3_/  |
#                 2   /3       3\  |
#                 ||               |
#   P2 -1- D2 -1- J3 ====4==== J4 -1- L2 -1- Q2
#
# Why it is hard: four trucks per excavator with slow loading (4 steps), so queues form at both; the
# short roads are single-lane and shared by loaded and empty trucks in both directions, and the detours
# through M are two steps longer. A truck choosing its own excavator, fill area and road by what it sees
# (every rule here does) sends most trucks down the single lanes, into each other and into the queues in
# bunches; the optimum spreads them over roads and excavators in phase.
name: large-pit-8
scale_m: 1.0
nodes:
  D1: {xy: [0, 0],  role: dump, capacity: 1}
  D2: {xy: [0, -4], role: dump, capacity: 1}
  J1: {xy: [1, 0],  role: junction}
  J3: {xy: [1, -4], role: junction}
  M:  {xy: [4, -2], role: junction}
  J2: {xy: [7, 0],  role: junction}
  J4: {xy: [7, -4], role: junction}
  L1: {xy: [8, 0],  role: load, capacity: 1}
  L2: {xy: [8, -4], role: load, capacity: 1}
  P1: {xy: [-1, 0], role: start}
  P2: {xy: [-1, -4], role: start}
  Q1: {xy: [9, 0],  role: start}
  Q2: {xy: [9, -4], role: start}
edges:
  - {from: P1, to: D1, length: 1}
  - {from: P2, to: D2, length: 1}
  - {from: D1, to: J1, length: 1}
  - {from: D2, to: J3, length: 1}
  - {from: J1, to: J2, length: 4, lanes: 1}
  - {from: J3, to: J4, length: 4, lanes: 1}
  - {from: J1, to: J3, length: 2, lanes: 1}
  - {from: J1, to: M,  length: 3}
  - {from: J3, to: M,  length: 3}
  - {from: M,  to: J2, length: 3}
  - {from: M,  to: J4, length: 3}
  - {from: J2, to: L1, length: 1}
  - {from: J4, to: L2, length: 1}
  - {from: L1, to: Q1, length: 1}
  - {from: L2, to: Q2, length: 1}
task: {target_loads: 16, load_steps: 4, dump_steps: 1, test_step_limit: 200, learn_step_limit: 10000}
trucks:
  - {id: 0, start: P1}
  - {id: 1, start: P2}
  - {id: 2, start: Q1}
  - {id: 3, start: Q2}
  - {id: 4, start: D1}
  - {id: 5, start: D2}
  - {id: 6, start: L1}
  - {id: 7, start: L2}
