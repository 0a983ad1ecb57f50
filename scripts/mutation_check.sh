#!/bin/bash
# Issue 13: each test named for a property must fail when the property is broken. This breaks each
# property once, in a scratch git worktree of HEAD (the work tree is untouched), runs the test named
# for it and prints its exit status: every line should read rc=1 (failed). About 5 minutes on 2 cores.
#   scripts/mutation_check.sh
set -u
ROOT=$(git rev-parse --show-toplevel)
PY=$ROOT/.venv/bin/python
WT=$(mktemp -d)/mut
LOGS=${MUTATION_LOGS:-$(mktemp -d)}
git -C "$ROOT" worktree add -q --detach "$WT" HEAD
trap 'git -C "$ROOT" worktree remove --force "$WT"' EXIT
cd "$WT"
run() { # name file sed-expr test-id
  local name=$1 file=$2 expr=$3 test=$4
  git checkout -q -- .
  sed -i "$expr" "$file"
  if git diff --quiet; then echo "$name: MUTATION NOT APPLIED"; return; fi
  nice -n 5 $PY -m pytest -q -p no:cacheprovider -x "$test" > $LOGS/$name.log 2>&1
  rc=$?
  echo "$name: rc=$rc ($([ $rc -ne 0 ] && echo 'the test caught it' || echo 'NOT CAUGHT')) $(tail -1 "$LOGS/$name.log")"
}
run floor_ignored services/local_controller/oddpg.py 's/return self.floor_start + f \* (self.floor_end - self.floor_start)/return 1.0/' tests/unit/test_trainer.py::test_short_training_run_beats_a_random_policy
run actor_never_learns common/rl/ddpg.py 's/        self.actor_opt.step()/        pass  # mutated: no actor step/' tests/unit/test_trainer.py::test_short_training_run_beats_a_random_policy
run policy_alone_gets_fallback services/global_planner/core.py 's/^                   fallback=False)/                   fallback=True)/' tests/unit/test_planner_train.py::test_a_short_sac_run_learns_to_plan_by_itself
run raw_output_doubled common/rl/ddpg.py 's/return (a_n \* self._half.numpy() + self._mid.numpy()).astype(np.float32)/return (2 * a_n * self._half.numpy() + self._mid.numpy()).astype(np.float32)/' tests/unit/test_controller_weights.py::test_every_shipped_weights_file_is_small_has_a_card_and_its_network_stays_within_limits
run q_filter_ties_pass common/rl/ddpg.py 's/better = (self._q(batch.obs, guide_n) > self._q(batch.obs, pi)).float()/better = (self._q(batch.obs, guide_n) >= self._q(batch.obs, pi)).float()/' tests/unit/test_rl_ddpg_dqn.py::test_ddpg_bc_term_reports_filter_share
git checkout -q -- .
echo "logs in $LOGS"
