set -e
cd ~/salt-runs/bc-data-seed1
[ -f data.hdf5 ] || ./salt dataset generate --env antmaze-medium --kind diverse --seed 1 --out data.hdf5
[ -f bc.safetensors ] || ./salt train-bc --dataset data.hdf5 --out bc.safetensors --hidden 512 --steps 100000
./salt eval --bc-checkpoint bc.safetensors --env antmaze-medium --trials 300 --batch-envs 10 --success-radius 1.0 --method bc --out eval-bc
