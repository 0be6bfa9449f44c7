# K GMStereo members, e.g. the seeds of `cmde-train-stereo -m seed=0,1,2,3,4`:
#   cmde-sidecars data=<name> ensemble=unimatch ensemble.checkpoints=[a.pth,b.pth,...]
_target_: cmde.stereo.ensemble.unimatch_ensemble
checkpoints: ???
config: scale1              # the members' GMStereo config: scale1 | scale2 | scale2-regrefine3
min_members: null           # GMStereo always answers; kept for mixed ensembles
batched: auto               # stack the members into one vmapped call: auto = on CUDA only; true | false
