//! Rendering a stereo pair, and Puma forward kinematics plus Jacobian.

use criterion::{Criterion, criterion_group, criterion_main};
use std::hint::black_box;
use vservo_schemas::{CameraSide, Preset};
use vservo_sim::{Puma560, Renderer, World};

fn render_pair(c: &mut Criterion) {
    let world = World::new(&Preset::Table1.scenario(), 1).unwrap();
    let mut renderer = Renderer::new(1);
    let mut image = image::RgbImage::new(384, 288);
    c.bench_function("render stereo pair 384x288", |b| {
        b.iter(|| {
            world.render(&mut renderer, CameraSide::Left, &mut image);
            world.render(&mut renderer, CameraSide::Right, &mut image);
            black_box(&image);
        })
    });
    // The head turns a little every frame, as it does while it tracks: the
    // backdrop is drawn afresh each time.
    let mut world = World::new(&Preset::Table1.scenario(), 1).unwrap();
    c.bench_function("render stereo pair 384x288, head moving", |b| {
        b.iter(|| {
            world.gaze.pan += 1e-4;
            world.render(&mut renderer, CameraSide::Left, &mut image);
            world.render(&mut renderer, CameraSide::Right, &mut image);
            black_box(&image);
        })
    });
}

fn kinematics(c: &mut Criterion) {
    let arm = Puma560::nominal();
    let q = [0.3, 0.6, -2.5, 0.4, 0.7, -0.2];
    c.bench_function("puma fk + jacobian", |b| {
        b.iter(|| black_box(arm.jacobian(black_box(&q))))
    });
}

criterion_group!(benches, render_pair, kinematics);
criterion_main!(benches);
