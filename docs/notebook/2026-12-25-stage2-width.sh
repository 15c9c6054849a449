#!/bin/bash
# one.sh TARGET STD: stage 2 from the bench's stage 1 at another std
T=$1; STD=$2
D=/tmp/b46s1/paper-workflow/$T/the_same__stage_1_warm_started_from_a_cloned_policy
/work/main/target/release/tgv-twin train --blender /usr/bin/blender --resume $D/stage1 --scene $D/scenes/tgv_array_8x6_calibrated.json \
  --lr 0.003 --lr-schedule linear --std $STD --start-params $D/stage1/best_params.json --steps 512 --out /tmp/s2/$T-$STD > /tmp/s2/$T-$STD.log 2>&1
grep "best KL" /tmp/s2/$T-$STD.log | tail -1
