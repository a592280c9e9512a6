# A larger pit for the eight-truck timing: two excavators with slow (5-step)
# loading, two fill areas, a single-lane road to the far excavator with a
# two-lane bypass, eight trucks parked around the hub J.
#
#   D1 -2- J ==3== L2        (== single lane)
#   D2 -3-/ \-2- L1
#            \-2- K -2- L2   (the bypass)
name: queue-pit-8
nodes:
  J:  {xy: [0, 0], role: junction}
  K:  {xy: [2, -2], role: junction}
  D1: {xy: [-2, 0], role: dump}
  D2: {xy: [-2, -2], role: dump}
  L1: {xy: [2, 1], role: load}
  L2: {xy: [3, 0], role: load}
  S0: {xy: [-1, 1], role: start}
  S1: {xy: [0, 1], role: start}
  S2: {xy: [1, 1], role: start}
  S3: {xy: [-1, -1], role: start}
  S4: {xy: [0, -1], role: start}
  S5: {xy: [1, -1], role: start}
  S6: {xy: [-3, 1], role: start}
  S7: {xy: [-3, -1], role: start}
edges:
  - {from: D1, to: J, length: 2}
  - {from: D2, to: J, length: 3}
  - {from: J, to: L2, length: 3, lanes: 1}
  - {from: J, to: L1, length: 2}
  - {from: J, to: K, length: 2}
  - {from: K, to: L2, length: 2}
  - {from: S0, to: J, length: 1}
  - {from: S1, to: J, length: 1}
  - {from: S2, to: J, length: 1}
  - {from: S3, to: J, length: 1}
  - {from: S4, to: J, length: 1}
  - {from: S5, to: K, length: 1}
  - {from: S6, to: D1, length: 1}
  - {from: S7, to: D2, length: 1}
task: {target_loads: 16, load_steps: 5, dump_steps: 1, test_step_limit: 200, learn_step_limit: 10000}
trucks:
  - {id: 0, start: S0}
  - {id: 1, start: S1}
  - {id: 2, start: S2}
  - {id: 3, start: S3}
  - {id: 4, start: S4}
  - {id: 5, start: S5}
  - {id: 6, start: S6}
  - {id: 7, start: S7}
