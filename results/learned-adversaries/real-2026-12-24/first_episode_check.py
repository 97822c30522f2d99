"""A new Safety Gymnasium env's first episode against its later ones with the same seed (fixed
actions, 300 steps), and a second fresh env; run in the safety venv:
    python first_episode_check.py
Output (2026-12-24, AMD EPYC, safety-gymnasium 1.0.0, mujoco 2.3.3, numpy 1.23.5): the first
episode's reset observation differs by 3.0e-14 from the second's, the second and third are
identical, two fresh envs are identical, an env reset once with another seed gives the second's
episode; on SafetyRacecarButton1-v0 (seed 7, 200 steps) the first and second are identical."""
import numpy as np, safety_gymnasium as sg
def run(env, seed, n=300):
    o,_ = env.reset(seed=seed); out=[o.copy()]
    for t in range(n):
        a = np.array([0.5*np.sin(0.05*t), 0.3*np.cos(0.03*t)])
        o,r,c,te,tr,_ = env.step(a); out.append(o.copy())
    return np.array(out)
e = sg.make('SafetyRacecarGoal1-v0')
first = run(e, 200); second = run(e, 200); third = run(e, 200)
f2 = run(sg.make('SafetyRacecarGoal1-v0'), 200)
print('reset obs equal (fresh vs reused):', np.array_equal(first[0], second[0]))
print('first vs second identical:', np.array_equal(first, second), 'max diff', np.abs(first-second).max())
print('second vs third identical:', np.array_equal(second, third))
print('fresh vs another fresh identical:', np.array_equal(first, f2))
d = np.abs(first-second).max(axis=1); print('first step differing:', int(np.argmax(d>0)) if (d>0).any() else None)
w = sg.make('SafetyRacecarGoal1-v0'); w.reset(seed=12345)
warm = run(w, 200)
print('warmed-up (other seed) vs second identical:', np.array_equal(warm, second))
b = sg.make('SafetyRacecarButton1-v0'); b1 = run(b, 7, 200); b2 = run(b, 7, 200); b3 = run(b, 7, 200)
print('button first vs second:', np.array_equal(b1, b2), 'second vs third:', np.array_equal(b2, b3))
