"""Slots of the arrays the compiled driver keeps its state and its output in.

Shared by the kernels and :mod:`drivers.compiled` (which allocates the arrays once and
reads them); plain integers, frozen into the compiled code as constants.
"""

from __future__ import annotations

from drivers.decoder import _RING, COUNTER_KEYS, MAX_CANDIDATES
from drivers.ranges import RANGE_COUNTER_KEYS

# --- ``ist``: the int64 state vector ---------------------------------------------
BUFLEN = 0  # bytes of the unfinished frame in store[ROW_BUF]
DISCARD = 1  # inside an oversize run: drop up to the next 0x00
PARTIAL = 2  # after a resync: the first frame may be a tail
LASTSEQ = 3  # seq of the newest accepted frame, -1: none
LASTHUB = 4  # its hub_time, ticks, -1: none
CONFIRMED = 5  # the newest seq rests on more than the first frame
SEEN = 6  # bit k: seq (newest - k) was accepted
NCAND = 7  # far-off frames held
STACK = 8  # frames queued for placement after a confirmed jump
N_EV = 9  # output: frames emitted by the last feed
N_ROUNDS = 10  # output: rounds converted by the last feed
N_ERR = 11  # output: frame errors of the last feed
CONVERT = 12  # 1: convert rounds to ranges, 0: decode only
SKIP_CONFLICTS = 13  # 1: conflict rounds are not converted (what the gateway does)
LASTRAW = 14  # range converter: raw hub_time of the latest frame, -1: none
TOTAL = 15  # range converter: continuous ticks of the latest frame
CNT = 16  # StreamDecoder counters, in COUNTER_KEYS order
RCNT = CNT + len(COUNTER_KEYS)  # RangeConverter counters, in RANGE_COUNTER_KEYS order
IST_LEN = RCNT + len(RANGE_COUNTER_KEYS)

# decoder counter slots used by the kernels
C_FRAMES = CNT + COUNTER_KEYS.index("frames")
C_ROUND = CNT + COUNTER_KEYS.index("ranging_round")
C_STATUS = CNT + COUNTER_KEYS.index("hub_status")
C_HELLO = CNT + COUNTER_KEYS.index("hello")
C_UNKNOWN = CNT + COUNTER_KEYS.index("unknown_type")
C_COBS = CNT + COUNTER_KEYS.index("cobs_error")
C_CRC = CNT + COUNTER_KEYS.index("crc_error")
C_LENGTH = CNT + COUNTER_KEYS.index("bad_length")
C_VERSION = CNT + COUNTER_KEYS.index("bad_version")
C_FIELD = CNT + COUNTER_KEYS.index("bad_field")
C_OVERSIZE = CNT + COUNTER_KEYS.index("oversize")
C_GAPS = CNT + COUNTER_KEYS.index("seq_gaps")
C_REBOOTS = CNT + COUNTER_KEYS.index("hub_reboots")
C_DUPLICATES = CNT + COUNTER_KEYS.index("duplicates")
C_LATE = CNT + COUNTER_KEYS.index("late")
C_CONFLICTS = CNT + COUNTER_KEYS.index("seq_conflicts")
C_OUTLIERS = CNT + COUNTER_KEYS.index("seq_outliers")
# range counter slots
R_ROUNDS = RCNT + RANGE_COUNTER_KEYS.index("rounds")
R_REBOOTS = RCNT + RANGE_COUNTER_KEYS.index("reboots")
R_UNKNOWN = RCNT + RANGE_COUNTER_KEYS.index("unknown_agents")
R_TX_INVALID = RCNT + RANGE_COUNTER_KEYS.index("tx_invalid")
R_MISSING = RCNT + RANGE_COUNTER_KEYS.index("missing")
R_IMPLAUSIBLE = RCNT + RANGE_COUNTER_KEYS.index("implausible")
R_REJECTS = RCNT + RANGE_COUNTER_KEYS.index("clock_rejects")
R_RELOCKS = RCNT + RANGE_COUNTER_KEYS.index("clock_relocks")

# --- ``store``: rows of frame bytes (each MAX_ENCODED long), lengths in ``slen`` ----
ROW_BUF = 0  # the unfinished frame
ROW_DEC = 1  # the decoded payload of the frame being placed
ROW_HELLO = 2  # wire bytes of the last accepted HELLO
ROW_CAND = 3  # MAX_CANDIDATES rows: held far-off frames
N_STACK = 8  # frames waiting for placement (a confirmed jump re-places the others)
ROW_STACK = ROW_CAND + MAX_CANDIDATES
RING = _RING  # slots of the window's wire bytes, by seq % RING
#: versions kept per ring slot: the accepted frame and up to this many - 1 conflicting
#: ones (StreamDecoder keeps them all; a fifth distinct frame with one seq inside the
#: window is then told from a repeat of the second by the newest four only)
RING_VERSIONS = 4
ROW_RING = ROW_STACK + N_STACK
N_ROWS = ROW_RING + RING * RING_VERSIONS
# ``cmeta`` columns (one row per held frame)
CM_SEQ, CM_TYPE, CM_HUB, CM_OVERRULED = 0, 1, 2, 3

# --- ``ev``: one row per emitted frame, in the order StreamDecoder returns them -----
EV_TYPE = 0  # 1 RANGING_ROUND, 2 HUB_STATUS, 3 HELLO
EV_SEQ = 1
EV_HUB = 2  # hub_time, ticks
EV_LOST = 3  # lost_before
EV_REBOOT = 4
EV_LATE = 5
EV_CONFLICT = 6
EV_ROUND = 7  # row of the round outputs; NOT_CONVERTED or REFUSED otherwise
EV_F0 = 8  # HUB_STATUS: n_anchors anchor_ok blinks_lost temperature;
#            HELLO: hub_serial firmware_version n_anchors; refused round: its n_anchors
EV_COLS = 12
NOT_CONVERTED = -1
REFUSED = -2

# --- ``err``: one row per dropped frame ------------------------------------------
ER_COUNTER = 0  # slot in ``ist`` of its counter (C_COBS ... C_OVERSIZE)
ER_KIND = 1  # which check failed (a K_* code below)
ER_A, ER_B, ER_C = 2, 3, 4  # the values its message names
ER_COLS = 5
K_COBS = 1  # code byte A at offset B runs past the end of the C-byte frame
K_SHORT = 2  # frame of A bytes shorter than header + CRC
K_LONG = 3  # frame of A bytes beyond MAX_FRAME
K_CRC = 4  # frame says A, payload gives B
K_VERSION = 5  # version A
K_ROUND_HEAD = 6  # round payload of A bytes shorter than its head
K_N_ANCHORS = 7  # n_anchors A
K_N_AGENTS = 8  # n_agents A
K_ROUND_LEN = 9  # A anchors and B agents, but a payload of C bytes
K_AGENT_255 = 10
K_AGENT_TWICE = 11  # agent id A twice
K_STATUS_LEN = 12  # HUB_STATUS payload of A bytes
K_HELLO_LEN = 13  # HELLO payload of A bytes
K_OVERSIZE = 14  # junk run of at least A bytes
