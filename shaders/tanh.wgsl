// tanh_c: tanh as the CPU backend computes it (`cpu::fast_tanh`), a 13/6 rational polynomial
// clamped where tanh is within an ulp of +-1 (the built-in may overflow or lose precision for
// large |x|). Not a kernel: prepended to the kernels that use it (see gpu/context.rs).

fn tanh_c(x_in: f32) -> f32 {
    let x = clamp(x_in, -7.905311, 7.905311);
    let x2 = x * x;
    var n = -2.7607685e-16;
    n = n * x2 + 2.000188e-13;
    n = n * x2 + -8.604672e-11;
    n = n * x2 + 5.122297e-8;
    n = n * x2 + 1.4857224e-5;
    n = n * x2 + 6.3726193e-4;
    n = n * x2 + 4.8935246e-3;
    n = n * x;
    var d = 1.1982584e-6;
    d = d * x2 + 1.1853471e-4;
    d = d * x2 + 2.2684346e-3;
    d = d * x2 + 4.893525e-3;
    return n / d;
}
