"""``ballplate campaign``: many randomized trials, each a complete isolated ``ballplate run`` stack, on Ray.

A campaign draws N problems from its seed (:func:`draw_trial`): start and goal uniform in the workspace square
(|x|, |y| <= ``params.workspace_half``, 0.165 m, the bound every plan must keep), the goal orientation uniform
on SO(3) (scipy ``Rotation.random``), and every imperfection the profile (and ``--perturb``) sets away from the
ideal world drawn around that value (:func:`draw_imperfections`). Trial ``i``'s seed depends on the campaign seed
and ``i`` only, so trial 3 of a 10-trial campaign is trial 3 of a 100-trial one, and ``--resume`` can extend.

Each trial is one ``python -m ballplate run --scenario custom ... --seed S --out DIR/trials/NNNN`` subprocess
(:func:`trial_argv`): its own router on a free loopback port, multicast scouting off in every session
(``ballplate_runtime.bus``), lockstep clock, so concurrent trials on one machine cannot see each other and each
is reproducible alone: the ``command`` recorded per trial is that argv. Ray schedules them (one CPU each, no
retries); a trial that exceeds ``--trial-timeout`` (wall s) gets SIGTERM (the launcher completes its records),
then SIGKILL, and is recorded failed with its reason; a crashed one too; the campaign goes on.

Outcomes come from the run's own verdict (exit status and report.json, which ``ballplate.report.judge`` made from
ground truth), never from what the high level believed. ``DIR/campaign.json`` (and ``campaign.csv``) are
rewritten atomically after every finished trial, so a Ctrl-C leaves a consistent partial campaign that
``--resume`` completes; ``campaign.png`` is drawn at the end.

Run directories come back to DIR: a trial scheduled on the driver's own machine writes into DIR directly; one
on another node of a cluster writes to a temporary directory there and returns it as a gzip'd tar in its result,
which the driver unpacks into ``DIR/trials/NNNN`` (records are ~15 MB a trial, most of it recording.rrd).

Layout, by concern: :mod:`.config` (CampaignConfig, its checks, CampaignError), :mod:`.draws` (the problems and
imperfections from the seed), :mod:`.trial` (one trial: its argv, the Ray task, its outcome and records),
:mod:`.summary` (campaign.json, campaign.csv, the printed lines), :mod:`.figure` (campaign.png),
:mod:`.ray_cluster` (starting or joining Ray) and :mod:`.runner` (the campaign: DIR, --resume, scheduling,
progress, Ctrl-C). Here: the names the CLI and the tests use.
"""
from .config import DEFAULT_SPREAD, DEFAULT_TRIAL_TIMEOUT, CampaignConfig, CampaignError
from .draws import draw_trial
from .figure import campaign_figure
from .ray_cluster import _probe as _probe  # the CLI probes --ray-address before run_campaign touches DIR
from .runner import check_out, run_campaign
from .summary import failure_cause, summarize, summary_lines, wilson_interval, write_outputs
from .trial import judged_ground_truth, run_trial, trial_argv, unpack_dir

__all__ = ["DEFAULT_SPREAD", "DEFAULT_TRIAL_TIMEOUT", "CampaignConfig", "CampaignError", "campaign_figure",
           "check_out", "draw_trial", "failure_cause", "judged_ground_truth", "run_campaign", "run_trial",
           "summarize", "summary_lines", "trial_argv", "unpack_dir", "wilson_interval", "write_outputs"]
