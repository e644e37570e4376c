# Tried 2026-12-24 as stage 9, not kept: DAgger episodes driven by stage 8's own policy (v5), labelled by the
# turning expert (--nearest-yaw --turn-within 0.04), merged into stage 8's mixture. v5 hovers above the first
# fruit with the tool turned away from its grasp yaw (docs/fruit-tiny.md, "Where the first pick fails"); these episodes
# hold the states its turns drift into, with the expert's way back.
#   palm-collect --variant paper:0.8,random:0.2 --compression lzf --out data/fruit-turn-dagger300 --episodes 300
#     --workers 2 --seed 60000 --nearest-yaw --turn-within 0.04 --detour-rate 0.15 --detour-max-steps 16
#     --detour-policy runs/fruit-tiny-cnn-turn-within-repeat3/ckpt       (10 min here; the 300 of 2026-12-24
#     were driven by palm/assets/checkpoints/fruit-tiny, v5 itself: these weights stored in bf16)
#   python -m palm.data.merge --out data/fruit-turn-dagger-mixed data/fruit-turn-dagger300 data/fruit-turn-mixed
#   palm-train policy --config configs/fruit-tiny-cnn-turn-dagger.yaml   (after stage 8)
# Measured (AMD EPYC AVX2, fp32, 2 threads, 13 min alone after a 1-min frame cache copied from stage 8's): held out at
# step 200 reach_cos 0.862, reach_cos_start 0.882, reach_cos_first 0.922 (v5: 0.865 / 0.903 / 0.860). Closed loop
# (exported as v5, `palm-eval --ckpt runs/fruit-tiny-cnn-turn-dagger/export --episodes 100 --workers 2 --seed 0`, 21 min
# beside a collection): 1.93 against v5's 2.32 (paired -0.39, SE 0.29), docs/results/fruit-tiny-cnn-turn-dagger. It picks
# the first fruit in 57% (v5 64%) and closes less (2.0 closes per episode against 2.8, a median 1.7 cm from the fruit,
# 59% holding it): more precise, more hesitant; the hover grew. The expert turns above the fruit before it descends, so
# DAgger states off the grasp yaw teach hovering while turning.
extends: fruit-tiny-cnn-turn-within-repeat3.yaml
data: data/fruit-turn-dagger-mixed
out: runs/fruit-tiny-cnn-turn-dagger
init_from: runs/fruit-tiny-cnn-turn-within-repeat3/ckpt
seed: 4
