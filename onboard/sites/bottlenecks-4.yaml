# Two single-lane bottlenecks in series with a passing bay: four trucks, two starting by the fill area
# and two by the excavator, on a haul road that narrows twice (J1==B1 and B2==J2, 2 long each) with a
# two-lane bay B1-B2 between the narrows, and a long two-lane bypass through K (8 against 5).
#
#   P0 -1-\                                        /-1- Q0
#          D -1- J1 ==2== B1 -1- B2 ==2== J2 -1- L
#   P1 -1-/       \________ 4 _ K _ 4 ________/   \-1- Q1
#
# Why it is hard: trucks meet head-on in one narrow or the other; a rule yields at the end of the narrow
# in front of it, or takes the bypass, one truck at a time, by what it sees now. The best plan known (40
# steps against the rules' 43) has empty trucks wait in the bay for loaded ones coming through the far
# narrow, so each narrow carries one direction at a time, timed across both, and sends a loaded truck
# round the bypass once.
name: bottlenecks-4
scale_m: 1.0
nodes:
  P0: {xy: [0, 0.5],  role: start}
  P1: {xy: [0, -0.5], role: start}
  D:  {xy: [1, 0],    role: dump, capacity: 1}
  J1: {xy: [2, 0],    role: junction}
  B1: {xy: [4, 0],    role: junction}
  B2: {xy: [5, 0],    role: junction}
  J2: {xy: [7, 0],    role: junction}
  L:  {xy: [8, 0],    role: load, capacity: 1}
  Q0: {xy: [9, 0.5],  role: start}
  Q1: {xy: [9, -0.5], role: start}
  K:  {xy: [4.5, -3], role: junction}
edges:
  - {from: P0, to: D,  length: 1}
  - {from: P1, to: D,  length: 1}
  - {from: D,  to: J1, length: 1}
  - {from: J1, to: B1, length: 2, lanes: 1}
  - {from: B1, to: B2, length: 1}
  - {from: B2, to: J2, length: 2, lanes: 1}
  - {from: J2, to: L,  length: 1}
  - {from: L,  to: Q0, length: 1}
  - {from: L,  to: Q1, length: 1}
  - {from: J1, to: K,  length: 4}
  - {from: K,  to: J2, length: 4}
task: {target_loads: 8, load_steps: 2, dump_steps: 1, test_step_limit: 200, learn_step_limit: 10000}
trucks:
  - {id: 0, start: P0}
  - {id: 1, start: Q0}
  - {id: 2, start: P1}
  - {id: 3, start: Q1}
