# liam predict on the leaderboard split tests_seen (no plan): the agent's own actions fed back.
data_source: data/alfred
split: tests_seen
annotations: first
max_steps: 200
output: outputs/predictions_tests_seen.json
