import json, random, subprocess, os, sys
B='/work/main/target/norl/release/tgv-twin'
P='/tmp/pred/predict'
spec=json.load(open('/work/main/scenes/tgv_array_8x6_calibrated.json'))['parameters']
truth=json.load(open('/tmp/pin/truth_0.json'))
worlds=[('165','renders','via.obj'),('150','renders','via.obj'),('135','renders','via.obj'),('165','renders-other-via','other_via.obj'),('135','renders-other-via','other_via.obj')]
def kl(img, tgt):
    o=subprocess.run([B,'histogram',img,'--target',tgt,'--json'],capture_output=True,text=True,check=True)
    return json.loads(o.stdout)['kl_from_target']
out=open('results.jsonl','a')
for delta in [0.01,0.02,0.05]:
    for pattern in range(2):
        rng=random.Random(100*pattern+7)
        p={}
        for q in spec:
            n=q['name']; r=q['max']-q['min']; s=rng.choice([-1,1])
            v=truth[n]+s*delta*r
            if v<q['min'] or v>q['max']: v=truth[n]-s*delta*r
            p[n]=v
        pf=f'p_{delta}_{pattern}.json'; json.dump(p,open(pf,'w'))
        for (pitch,rdir,mesh) in worlds:
            base=f'{P}/scenes/0x0_64/{pitch}/base.json'
            img=f'img_{delta}_{pattern}_{pitch}_{rdir}.png'
            if not os.path.exists(img):
                subprocess.run([B,'render','--blender','/usr/bin/blender','--scene',base,'--mesh',f'{P}/{mesh}','--params',pf,'--seed','4000','--out',img],capture_output=True,check=True)
            t=f'{P}/scenes/0x0_64/{pitch}/{rdir}/truth0.png'; f=f'{P}/scenes/0x0_64/{pitch}/{rdir}/floor0.png'
            ratio=kl(img,t)/kl(f,t)
            rec=dict(delta=delta,pattern=pattern,world=f'{pitch} {rdir}',ratio=ratio)
            print(rec, flush=True); out.write(json.dumps(rec)+'\n'); out.flush()
