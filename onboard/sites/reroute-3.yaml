# Rerouting beats yielding: three trucks, one excavator and one fill area joined by a single-lane haul
# road (3 long) whose two-lane bypass (5 long) is only slightly longer.
#
#   P0 -1-\                 /-1- Q
#          D -1- J1 ==3== J2 -1- L
#   P1 -1-/       \_2_ J3 _3_/
#
# Why it is hard: every rule (greedy, queue-aware, reroute) sends all three trucks down the short lane,
# where they meet and yield at its ends, or reroutes one only once a meeting is already coming. The
# optimum gives one truck the bypass both ways and keeps the other two on the lane half a cycle apart,
# so nobody ever waits: a division of roads that no truck's own shortest-route choice arrives at.
name: reroute-3
scale_m: 1.0
nodes:
  P0: {xy: [-1, 1],   role: start}
  P1: {xy: [-1, -1],  role: start}
  D:  {xy: [0, 0],    role: dump, capacity: 1}
  J1: {xy: [1, 0],    role: junction}
  J2: {xy: [4, 0],    role: junction}
  L:  {xy: [5, 0],    role: load, capacity: 1}
  Q:  {xy: [6, 0],    role: start}
  J3: {xy: [2.5, -2], role: junction}
edges:
  - {from: P0, to: D,  length: 1}
  - {from: P1, to: D,  length: 1}
  - {from: D,  to: J1, length: 1}
  - {from: J1, to: J2, length: 3, lanes: 1}
  - {from: J2, to: L,  length: 1}
  - {from: L,  to: Q,  length: 1}
  - {from: J1, to: J3, length: 2}
  - {from: J3, to: J2, length: 3}
task: {target_loads: 8, load_steps: 2, dump_steps: 1, test_step_limit: 200, learn_step_limit: 10000}
trucks:
  - {id: 0, start: P0}
  - {id: 1, start: Q}
  - {id: 2, start: P1}
