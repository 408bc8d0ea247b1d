//! The 1 kHz loop never allocates in steady state. A counting global allocator sees every
//! allocation in this test process; while the main thread sleeps, the only running code is the
//! adapter's real-time thread and the in-process mock, so the count must not move.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use farl_core::{CartesianVelocityConfig, MotionHandle, Robot, Twist};
use farl_hw::franka::{Franka, FrankaConfig};
use farl_hw::mock::{MockConfig, MockFranka, MockMode};

struct Counting;

static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn steady_state_cycles_do_not_allocate() {
    let mock = MockFranka::start(MockConfig {
        mode: MockMode::Lockstep,
        ..MockConfig::default()
    })
    .unwrap();
    let mut robot = Franka::new(FrankaConfig {
        addr: mock.addr().to_string(),
        ..FrankaConfig::default()
    });
    robot.connect().unwrap();
    let mut motion = robot
        .start_motion(&CartesianVelocityConfig::default())
        .unwrap();
    motion.set_target(Twist::linear(0.02, 0.0, 0.0)).unwrap();
    std::thread::sleep(Duration::from_millis(100));
    let cycles_before = mock.stats().commands_applied;
    let before = ALLOCATIONS.load(Ordering::SeqCst);
    std::thread::sleep(Duration::from_millis(300));
    let after = ALLOCATIONS.load(Ordering::SeqCst);
    let cycles = mock.stats().commands_applied - cycles_before;
    motion.stop().unwrap();
    motion.wait().unwrap();
    assert!(cycles > 200, "the loop ran ({cycles} cycles)");
    assert_eq!(after - before, 0, "allocations during {cycles} cycles");
}
