import json, subprocess, sys, os
B='/work/main/target/norl/release/tgv-twin'; P='/tmp/pred/predict'
K=int(os.environ.get('K','0')); t=json.load(open(f'/tmp/pin/truth_{K}.json'))
for name,d in [(a, float(b)) for a,b in (x.split('=') for x in sys.argv[1:])]:
    p=dict(t); p[name]+=d; pf=f'one{K}_{name}_{d}.json'; json.dump(p,open(pf,'w'))
    img=f'one{K}_{name}_{d}.png'
    subprocess.run([B,'render','--blender','/usr/bin/blender','--scene',f'{P}/scenes/0x0_64/165/base.json','--mesh',f'{P}/via.obj','--params',pf,'--seed','4000','--out',img],capture_output=True,check=True)
    tr=f'{P}/scenes/0x0_64/165/renders/truth{K}.png'; fl=f'{P}/scenes/0x0_64/165/renders/floor{K}.png'
    k=lambda i: json.loads(subprocess.run([B,'histogram',i,'--target',tr,'--json'],capture_output=True,text=True).stdout)
    a=k(img); print(name, d, 'ratio', a['kl_from_target']/k(fl)['kl_from_target'], 'mean', a['channel_means'][0], flush=True)
