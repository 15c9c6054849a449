import json, random
s = json.load(open('scene.json'))
P = s['parameters']
rng = random.Random(46)
jobs = []
def write(name, vals):
    json.dump({p['name']: v for p, v in zip(P, vals)}, open(f'p/{name}.json', 'w'))
for k in range(6):
    vals = [p['min'] + (p['max'] - p['min']) * (0.1 + 0.8 * rng.random()) for p in P]
    write(f't{k}', vals)
    jobs.append(f't{k} t{k}_32 {777+k} 32')
    for sd in (1, 2):
        jobs.append(f't{k} t{k}_s{sd} {sd} 4')
for k in range(240):
    vals = [p['min'] + (p['max'] - p['min']) * rng.random() for p in P]
    write(f'x{k}', vals)
    jobs.append(f'x{k} x{k} {1000+k} 4')
open('jobs.txt', 'w').write('\n'.join(jobs) + '\n')
