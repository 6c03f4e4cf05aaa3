//! One hybrid filter update: 6 LEDs in both cameras plus the kinematic pose,
//! from the same prior every time.

use criterion::{Criterion, criterion_group, criterion_main};
use rand::SeedableRng;
use std::hint::black_box;
use vservo_fusion::{Filter, FilterConfig, Variant};
use vservo_schemas::Preset;
use vservo_sim::{FRAME_DT_S, World};
use vservo_synthetic as synthetic;

fn update(c: &mut Criterion) {
    let mut world = World::new(&Preset::Table1.scenario(), 1).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let z = synthetic::measure(&mut world, &mut rng, 0.3, [false; 2]);
    let start = synthetic::initial_state(&world, &z).unwrap();
    let mut filter = Filter::new(Variant::Hybrid, FilterConfig::default(), start).unwrap();
    world.step(&synthetic::wander(0.0));
    filter.predict(FRAME_DT_S).unwrap();
    let z = synthetic::measure(&mut world, &mut rng, 0.3, [false; 2]);
    let geometry = synthetic::geometry(&world);
    c.bench_function("hybrid IEKF update (12 LED images + kinematic pose)", |b| {
        b.iter_batched_ref(
            || filter.clone(),
            |f| black_box(f.update(&geometry, &z).unwrap()),
            criterion::BatchSize::SmallInput,
        )
    });
    c.bench_function("hybrid IEKF predict", |b| {
        b.iter_batched_ref(
            || filter.clone(),
            |f| f.predict(black_box(FRAME_DT_S)).unwrap(),
            criterion::BatchSize::SmallInput,
        )
    });
}

criterion_group!(benches, update);
criterion_main!(benches);
