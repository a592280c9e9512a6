# Two single-lane bottlenecks in series with a passing bay: four trucks, two starting by the fill area
# and two by the excavator, on a haul road that narrows twice: a short narrow J1==B1 (2 long) and a long
# one B2==J2 (5 long), with a two-lane passing bay B1-B2 (2 long) between them. No other way round.
#
#   P0 -1-\                                               /-1- Q0
#          D -1- J1 ==2== B1 -2- B2 ======5====== J2 -1- L
#   P1 -1-/               \_ bay _/                       \-1- Q1
#
# Why it is hard: the long narrow sets the pace, and every change of direction in it costs its whole
# length. A rule enters a narrow whenever no partner in it is coming the other way (or about to enter
# at its far end) and gives a loaded truck the right of way, so trucks trickle through the long narrow
# one or two at a time as they come, in alternating directions: empty trucks stand in the bay while
# loaded ones come out one by one, and loaded ones wait at J2 for an empty one that just went in, while
# the excavator idles. The best plan (45 steps against the rules' 58, proven optimal) runs the long
# narrow in convoys: the empty pair waits in the bay while the loaded pair comes through, they pass in
# the bay, and then the narrow carries all four trucks to the excavator and all four back, three
# convoys in the whole task.
name: bottlenecks-4
scale_m: 1.0
nodes:
  P0: {xy: [0, 0.5],   role: start}
  P1: {xy: [0, -0.5],  role: start}
  D:  {xy: [1, 0],     role: dump, capacity: 1}
  J1: {xy: [2, 0],     role: junction}
  B1: {xy: [4, 0],     role: junction}
  B2: {xy: [6, 0],     role: junction}
  J2: {xy: [11, 0],    role: junction}
  L:  {xy: [12, 0],    role: load, capacity: 1}
  Q0: {xy: [13, 0.5],  role: start}
  Q1: {xy: [13, -0.5], role: start}
edges:
  - {from: P0, to: D,  length: 1}
  - {from: P1, to: D,  length: 1}
  - {from: D,  to: J1, length: 1}
  - {from: J1, to: B1, length: 2, lanes: 1}
  - {from: B1, to: B2, length: 2}
  - {from: B2, to: J2, length: 5, lanes: 1}
  - {from: J2, to: L,  length: 1}
  - {from: L,  to: Q0, length: 1}
  - {from: L,  to: Q1, length: 1}
task: {target_loads: 6, load_steps: 2, dump_steps: 1, test_step_limit: 200, learn_step_limit: 10000}
trucks:
  - {id: 0, start: P0}
  - {id: 1, start: Q0}
  - {id: 2, start: P1}
  - {id: 3, start: Q1}
