# Three trucks on a small pit for fast planner tests: one excavator behind a single-lane road with a
# two-lane bypass, and a second excavator on a spur.
name: tiny3
nodes:
  P:  {xy: [0, 0], role: start}
  D:  {xy: [1, 0], role: dump}
  J1: {xy: [2, 0], role: junction}
  J2: {xy: [4, 0], role: junction}
  L:  {xy: [5, 0], role: load}
  Q:  {xy: [6, 0], role: start}
  J3: {xy: [3, -2], role: junction}
  R:  {xy: [0, -1], role: start}
edges:
  - {from: P,  to: D,  length: 1}
  - {from: D,  to: J1, length: 1}
  - {from: J1, to: J2, length: 2, lanes: 1}
  - {from: J2, to: L,  length: 1}
  - {from: L,  to: Q,  length: 1}
  - {from: J1, to: J3, length: 2}
  - {from: J3, to: J2, length: 2}
  - {from: R,  to: D,  length: 1}
task: {target_loads: 3, load_steps: 2, dump_steps: 1, test_step_limit: 200, learn_step_limit: 10000}
trucks:
  - {id: 0, start: P}
  - {id: 1, start: Q}
  - {id: 2, start: R}
