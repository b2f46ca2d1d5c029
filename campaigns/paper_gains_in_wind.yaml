# The paper's formation over forward gain and wind, three seeds each (gusts and noise drawn
# per seed): python -m flights.campaign campaigns/paper_gains_in_wind.yaml
name: paper_gains_in_wind
mission: ../mission/paper_table3.yaml
flavour: ardupilot
seeds: 3
grid:
  formation.gains.forward.kp: [1.5, 2.0, 2.5]
  environment.wind.speed: [0.0, 3.0]
random:
  draws: 2
  seed: 7
  params:
    environment.wind.from: {uniform: [0, 360]}
    environment.wind.gusts: {choice: [0.0, 0.3]}
