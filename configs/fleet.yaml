# A fleet of five agents on this machine (loopback). Their autopilots are `kind: static`: vehicles
# that never move (the assignment runs, nothing flies); `fleet demo` flies simulated PX4/ArduPilot
# vehicles, and a real drone has `kind: mavlink`. Start each agent with
#   fleet agent start --config configs/fleet.yaml --id r0      (r1 ... r4 likewise)
# then from another shell
#   fleet goals send configs/goals/square.yaml --config configs/fleet.yaml
# For drones, give each robot its radio address in `listen` (or leave listen out and let the
# Zenoh file's scouting find peers) and an autopilot entry of agent.autopilot (kind: mavlink).
fleet: demo
robots:
  - id: r0
    listen: tcp/127.0.0.1:7451
    autopilot: {kind: static, position: [-10, -10, 0]}
  - id: r1
    listen: tcp/127.0.0.1:7452
    autopilot: {kind: static, position: [-5, -10, 0]}
  - id: r2
    listen: tcp/127.0.0.1:7453
    autopilot: {kind: static, position: [0, -10, 0]}
  - id: r3
    listen: tcp/127.0.0.1:7454
    autopilot: {kind: static, position: [5, -10, 0]}
  - id: r4
    listen: tcp/127.0.0.1:7455
    autopilot: {kind: static, position: [10, -10, 0]}
ground_station:
  id: ground-station  # also the common name of its certificate (access control)
  listen: tcp/127.0.0.1:7450
# Who hears whom in a mission's exchanges: all (everyone reachable), range (disk graph over the
# positions the robots join a mission with, metres), or list (links: {r0: [r1, r2], ...}).
neighbours: {mode: range, range: 30}
method: dhba           # what the agents run: dhba (default), dgnn, cbaa, lh, dcapt, auction, dgnn-auction
# rounds: 5            # L; left out: 5, or dgnn's model's own L (they must agree)
# msg_bytes: 1400      # cap on one robot's message per exchange (one Wi-Fi / UDP frame); 0: no cap
# exchanges_max: 12    # cap on the method's and the resolution's exchanges together
#                      (dgnn: its L rounds, then as many decode hops as fit; none: the argmax)
# When robots come and go during a mission the others re-plan the goals (docs/protocol.md):
# reassign: {on_loss: true, on_join: true, arrived: keep, queue: false, delay: 0.05}
#   arrived: keep (robots at their goals stay) or replan; queue: a robot at its goal takes the
#   next unserved goal; delay: s that gathers losses close together into one re-plan
round_timeout: 0.5     # s a round waits for a neighbour before going on without it
barrier_timeout: 2.0   # s the start barrier waits for the live robots to join
resend_share: 0.33     # a robot still waiting repeats its messages after this share of round_timeout
                       # (a lost message costs that, not the link for the exchange); 0: never
refine: auto           # after the resolution, settle what it left between robots that do not hear
                       # each other, then this many rounds of goal swaps within leaders' groups and
                       # between pairs of neighbours (fleet/refine.py); auto: 8 up to 48 robots,
                       # one per 6 robots beyond (longer chains to undo); 0: off
state_period: 0.25     # s between state messages
model: null            # model file; null = the one shipped with the package
decode: match          # dgnn's decision: match (the best joint choice of the robots within
                       # decode_hops hops, by the model's logits) or argmax (the paper's: its own best goal)
decode_hops: 2         # dgnn's match: exchanges after the model's rounds (the first ~360 B, the
                       # next relay the rows heard, cut to msg_bytes)
# Relative to this file; a bare name not found here is the project's configs/ file of that name.
zenoh: zenoh-loopback.json5
# certs: certs         # mTLS + access control: `fleet certs init --config configs/fleet.yaml`
# signing: true        # with certs (the default then): every message's sender checked (docs/protocol.md)
# clock_skew: 30       # s: goal sets and commands dated further from this robot's clock are refused
# silence_failsafe: 30 # s a flying robot may hear no other robot before it runs its failsafe (null: never)
#                      # (and use tls/ endpoints in listen)
geofence: {min: [-50, -50, 0], max: [50, 50, 30]}
goal_separation: 2.0   # m: a goal set with two goals closer than this is refused
default_altitude: 5.0  # m (z) for goals that give none; left out, every goal must give z
