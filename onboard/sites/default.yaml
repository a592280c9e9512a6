# The default borrow-pit site, modelled on the study's overhead view (its Fig. 3).
#
#   P(start 0) -1- D(fill) -1- J1 ==5== J2 -1- L(excavator) -1- Q(start 1)
#                               \_5_ J3 _5_/
#
# == is a single-lane road (both directions, no passing); the loop via J3 is two-lane.
name: borrow-pit-default
scale_m: 1.0
nodes:
  P:  {xy: [0, 0],   role: start}
  D:  {xy: [1, 0],   role: dump, capacity: 1}
  J1: {xy: [2, 0],   role: junction}
  J2: {xy: [7, 0],   role: junction}
  L:  {xy: [8, 0],   role: load, capacity: 1}
  Q:  {xy: [9, 0],   role: start}
  J3: {xy: [4.5, -4], role: junction}
edges:
  - {from: P,  to: D,  length: 1}
  - {from: D,  to: J1, length: 1}
  - {from: J1, to: J2, length: 5, lanes: 1}
  - {from: J2, to: L,  length: 1}
  - {from: L,  to: Q,  length: 1}
  - {from: J1, to: J3, length: 5}
  - {from: J3, to: J2, length: 5}
task: {target_loads: 8, load_steps: 2, dump_steps: 1, test_step_limit: 200, learn_step_limit: 10000}
trucks:
  - {id: 0, start: P}
  - {id: 1, start: Q}
