# A small site for fast learning tests: a single-lane road with a short bypass.
name: tiny
nodes:
  P:  {xy: [0, 0], role: start}
  D:  {xy: [1, 0], role: dump}
  J1: {xy: [2, 0], role: junction}
  J2: {xy: [4, 0], role: junction}
  L:  {xy: [5, 0], role: load}
  Q:  {xy: [6, 0], role: start}
  J3: {xy: [3, -2], role: junction}
edges:
  - {from: P,  to: D,  length: 1}
  - {from: D,  to: J1, length: 1}
  - {from: J1, to: J2, length: 2, lanes: 1}
  - {from: J2, to: L,  length: 1}
  - {from: L,  to: Q,  length: 1}
  - {from: J1, to: J3, length: 2}
  - {from: J3, to: J2, length: 2}
task: {target_loads: 2, load_steps: 1, dump_steps: 1, test_step_limit: 200, learn_step_limit: 10000}
trucks:
  - {id: 0, start: P}
  - {id: 1, start: Q}
