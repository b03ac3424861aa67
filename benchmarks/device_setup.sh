# Installs the wheels carried in .wheels (mujoco, mujoco-mjx and their pure-Python deps) on the
# GPU machine, which has jax but no MuJoCo and no internet: `source benchmarks/device_setup.sh`.
pip install --target /tmp/py --no-deps -q .wheels/*.whl 2>&1 | tail -2
export PYTHONPATH=/tmp/py:.
python -c "import mujoco; from mujoco import mjx; print('mujoco', mujoco.__version__, 'mjx ok')" 2>&1 | tail -3
python -c "import jax; print(jax.__version__, jax.devices())"
