"""The configuration of short simulated studies for tests (TOML text).

One subject's session in a second or two of CPU: games from a late position (a few moves),
no BVP/ACC/TEMP streams, a slow head camera, the real interpreters; every knob a test turns
is a keyword. ``fen=""`` plays from the start position.
"""

from __future__ import annotations

#: a late position: a game of a few moves
LATE_FEN = "B:W18,22,26,27,31:B3,6,9,10,13"

_TEMPLATE = """\
seed = {seed}
[clock]
mode = "virtual"
[recording]
dir = "recordings"
[drivers.sim]
subjects = {subjects}
skill_levels = [3, 2, 4]
bvp_hz = 0.0
acc_hz = 0.0
temp_hz = 0.0
head_fps = 0.5
between_subjects_s = {between_s}
max_session_s = {max_session_s}
grasp_failure_rate = 0.0
[drivers.sim.defaults]
think_median_s = {think}
[interpreters.eda_arousal]
[interpreters.facial_emotion]
mode = "sim"
[interpreters.board_state]
camera = "arm"
[session]
games_per_session = {games}
between_games_s = 5
first_move = "random"
[policy]
{policy}
[game]
start_level = 2
{fen_line}max_plies = {plies}
{extra}
"""


def short_study(*, seed: int = 3, subjects: int = 2, games: int = 2,
                policy: str = 'policy = "random"', plies: int = 10, fen: str = LATE_FEN,
                think_s: float = 10.0, between_s: float = 30.0, max_session_s: float = 10800.0,
                extra: str = "") -> str:
    """TOML of a short simulated study (see the module docstring); ``extra`` is appended."""
    return _TEMPLATE.format(
        seed=seed, subjects=subjects, games=games, policy=policy, plies=plies,
        fen_line=f'start_fen = "{fen}"\n' if fen else "", think=think_s, between_s=between_s,
        max_session_s=max_session_s, extra=extra)
