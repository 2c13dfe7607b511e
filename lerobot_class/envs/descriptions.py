"""The instruction of each task: the ``task`` its recorded frames carry and its env's ``task_description``.

lerobot-eval reads ``task_description`` and ``task`` from every sub-env; under an ``AsyncVectorEnv``
(``--eval.batch_size`` > 1, LeRobot's default on machines with 3+ cores) a missing attribute kills the
worker, so each of the project's envs has one, and recording and evaluation share these strings.
"""

PUSHT = "Push the T-shaped block onto the T-shaped target."
ALOHA = {  # by gym_aloha's internal task name; the strings LeRobot's Aloha sim datasets carry
    "transfer_cube": "Pick up the cube with the right arm and transfer it to the left arm.",
    "insertion": "Insert the peg into the socket.",
}
FETCH_PUSH = "Push the block to the red goal on the table."
