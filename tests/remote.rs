//! Workers anywhere (protocol 4): workers started by `--worker` lines on a
//! "host" that cannot see the client's folder (`common::RemoteHost`), so the
//! scene, the mesh and the images travel over stdin and stdout only; they
//! render what local workers render, and a killed one is restarted. An older
//! protocol is refused, a bad worker line is named, a device that is not
//! there is refused, and the device choice is checked against the list
//! Blender reports.

mod common;

use std::collections::BTreeMap;
use std::path::Path;

use common::{stderr, tgv, RemoteHost};
use tgv_twin::twin::{self, Backend, Device, RenderJob, Renderer, RendererOptions, WorkerLine};

fn jobs(n: usize) -> Vec<RenderJob> {
    (0..n)
        .map(|i| {
            let params = BTreeMap::from([("sun_energy".to_string(), 2.0 + i as f64)]);
            RenderJob {
                mask: (i == 0).then(|| "mask.png".into()),
                ..RenderJob::new(params, format!("r{i}.png"), 7)
            }
        })
        .collect()
}

#[test]
fn workers_that_share_no_folder_render_what_local_workers_render() {
    let Some(blender) = common::blender() else { return };
    let client = tempfile::tempdir().unwrap();
    let (scene, mesh) = (common::ci_scene(client.path(), 64, 48, 4), common::small_mesh(client.path()));
    let host = RemoteHost::new(client.path());
    let line: WorkerLine = host.line(&blender).parse().unwrap();
    let backend = Backend { workers: vec![line.clone(), line], device: None };
    let remote_out = client.path().join("remote");
    let remote =
        Renderer::start(&RendererOptions::new(&blender, &scene, &mesh, &remote_out).backend(backend))
            .unwrap();
    assert_eq!(remote.workers(), 2);
    let got = remote.render(jobs(4)).unwrap();
    let local = Renderer::start(&RendererOptions::new(&blender, &scene, &mesh, &client.path().join("local")))
        .unwrap();
    let want = local.render(jobs(4)).unwrap();
    for (g, w) in got.iter().zip(&want) {
        assert!(g.path.starts_with(remote_out.canonicalize().unwrap()), "{}", g.path.display());
        assert_eq!(
            twin::load_rgb(&g.path).unwrap(),
            twin::load_rgb(&w.path).unwrap(),
            "{}",
            g.path.display()
        );
    }
    let mask = got[0].mask.as_ref().expect("the mask came back");
    assert_eq!(twin::load_rgb(mask).unwrap(), twin::load_rgb(want[0].mask.as_ref().unwrap()).unwrap());
    // Nothing left on the host: inline images are removed there once sent.
    let left: Vec<_> = std::fs::read_dir(host.dir.path().join("home")).unwrap().collect();
    assert!(left.is_empty(), "{left:?}");

    // A remote worker killed mid-batch is started again and its render retried.
    let victim = remote.pids()[0];
    let killer = std::thread::spawn(move || {
        std::thread::sleep(std::time::Duration::from_millis(300));
        std::process::Command::new("kill").args(["-9", &victim.to_string()]).status().unwrap();
    });
    let slow = jobs(4).into_iter().map(|j| RenderJob { samples: Some(64), ..j }).collect();
    let again = remote.render(slow).unwrap();
    killer.join().unwrap();
    assert_eq!(again.len(), 4);
    assert_eq!((remote.restarts(), remote.repeats()), (1, 1));
    println!("client folder hidden from the workers: {}", host.isolated);
}

#[test]
fn an_older_protocol_is_refused_naming_the_worker() {
    let client = tempfile::tempdir().unwrap();
    let (scene, mesh) = (twin::default_scene(), common::small_mesh(client.path()));
    let scripts = client.path().join("old_scripts");
    std::fs::create_dir_all(&scripts).unwrap();
    // A worker of protocol 3: its hello is all it needs to say.
    std::fs::write(
        scripts.join("worker.py"),
        "import json, sys\nfor line in sys.stdin:\n    r = json.loads(line)\n    print('@tgv-twin@ ' + json.dumps({'id': r.get('id'), 'ok': True, 'protocol': 3, 'blender': '3.4.1'}), flush=True)\n",
    )
    .unwrap();
    let line: WorkerLine = format!("scripts={} python3", scripts.display()).parse().unwrap();
    let backend = Backend { workers: vec![line], device: None };
    let out = client.path().join("out");
    let err =
        Renderer::start(&RendererOptions::new(Path::new("blender"), &scene, &mesh, &out).backend(backend))
            .err()
            .expect("protocol 3 refused")
            .to_string();
    assert!(
        err.contains("speaks protocol 3") && err.contains("python3") && err.contains("blender_scripts"),
        "{err}"
    );
}

#[test]
fn bad_worker_lines_are_named() {
    let client = tempfile::tempdir().unwrap();
    let mesh = common::small_mesh(client.path());
    let backend = Backend { workers: vec!["/nonexistent/blender-9 -x".parse().unwrap()], device: None };
    let opts =
        RendererOptions::new(Path::new("blender"), &twin::default_scene(), &mesh, &client.path().join("o"));
    let err = Renderer::start(&opts.backend(backend)).err().expect("no such command").to_string();
    assert!(err.contains("could not start worker `/nonexistent/blender-9 -x"), "{err}");
    // On the command line, before anything starts or is written.
    let out = client.path().join("img.png");
    let m = mesh.to_str().unwrap();
    for (flag, value, named) in [
        ("--worker", "", "no command"),
        ("--worker", "threads=0 ssh -T a blender", "threads=0"),
        ("--worker", "ssh 'a blender", "unbalanced quotes"),
        ("--workers-file", "/nonexistent/workers.txt", "/nonexistent/workers.txt"),
    ] {
        let o = tgv(&["render", "--mesh", m, "--out", out.to_str().unwrap(), flag, value]);
        assert_eq!(o.status.code(), Some(2), "{flag} {value:?}: {}", stderr(&o));
        assert!(stderr(&o).contains(named), "{flag} {value:?}: {}", stderr(&o));
        assert!(!out.exists());
    }
}

/// The device Blender does not have is refused with what it found (no
/// GPU here; where there is one, the test checks it renders there instead).
#[test]
fn a_device_that_is_not_there_is_refused_with_what_was_found() {
    let Some(blender) = common::blender() else { return };
    let client = tempfile::tempdir().unwrap();
    let (scene, mesh) = (common::ci_scene(client.path(), 32, 24, 1), common::small_mesh(client.path()));
    let opts = RendererOptions::new(&blender, &scene, &mesh, &client.path().join("o"));
    let cpu = Renderer::start(&opts.clone()).unwrap();
    let found = cpu.hello().devices.clone();
    drop(cpu);
    let backend = Backend { workers: Vec::new(), device: Some(Device::Cuda) };
    match Renderer::start(&opts.clone().backend(backend)) {
        Err(e) => {
            let e = e.to_string();
            assert!(e.contains("CUDA") && e.contains("it found") && e.contains("(CPU)"), "{e}");
        }
        Ok(r) => assert!(r.devices().iter().all(|d| d.kind == "CUDA"), "{:?}", r.devices()),
    }
    let o = tgv(&["render", "--mesh", mesh.to_str().unwrap(), "--out", "x.png", "--device", "tpu"]);
    assert!(o.status.code() == Some(2) && stderr(&o).contains("unknown render device"), "{}", stderr(&o));

    // The choice itself, against the list this Blender reports (plain Python, no bpy).
    let test = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/test_devices.py");
    let o = std::process::Command::new("python3")
        .arg(&test)
        .env("TGV_FOUND_DEVICES", serde_json::to_string(&found).unwrap())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}{}", String::from_utf8_lossy(&o.stdout), stderr(&o));
}
