//! Every WGSL shader parses and validates with naga (no device needed), and declares the
//! entry points the GPU backend launches.

use lanegcn::backend::gpu::Shader;

fn module(sh: Shader) -> naga::Module {
    let src = sh.source();
    let m = naga::front::wgsl::parse_str(src)
        .unwrap_or_else(|e| panic!("{}: {}", sh.file(), e.emit_to_string(src)));
    let mut v = naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::default(),
    );
    v.validate(&m)
        .unwrap_or_else(|e| panic!("{}: {}", sh.file(), e.emit_to_string(src)));
    m
}

#[test]
fn every_shader_parses_and_validates() {
    for sh in Shader::ALL {
        module(sh);
    }
}

#[test]
fn every_shader_file_is_known_to_the_backend() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/shaders");
    let known: Vec<&str> = Shader::ALL.iter().map(|s| s.file()).collect();
    for e in std::fs::read_dir(dir).unwrap() {
        let name = e.unwrap().file_name().into_string().unwrap();
        if name.ends_with(".wgsl") {
            assert!(
                known.contains(&name.as_str()),
                "shaders/{name} is not in Shader::ALL"
            );
        }
    }
}

#[test]
fn entry_points_match_the_cpu_op_names() {
    let want: &[(Shader, &[&str])] = &[
        (
            Shader::Matmul,
            &["gemm", "gemm_reduce", "col_sums_partial", "col_sums_reduce"],
        ),
        (Shader::Conv1d, &["im2col", "col2im"]),
        (
            Shader::Norm,
            &[
                "group_norm_forward",
                "group_norm_backward",
                "group_norm_backward_params",
                "group_norm_backward_reduce",
            ],
        ),
        (
            Shader::Elementwise,
            &[
                "relu_forward",
                "relu_backward",
                "add_forward",
                "add_acc",
                "upsample2_forward",
                "upsample2_backward",
                "last_step_forward",
                "last_step_backward",
                "concat_cols",
                "split_cols",
                "repeat_rows",
                "sum_row_groups",
                "dest_offsets",
                "pair_add",
            ],
        ),
        (Shader::Laneconv, &["csr_gather_sum"]),
        (
            Shader::Loss,
            &[
                "pred_loss_actor",
                "pred_loss_reduce",
                "pred_loss_grad_cls",
                "pred_loss_grad_off",
            ],
        ),
        (Shader::Adam, &["adam_step"]),
    ];
    for (sh, names) in want {
        let m = module(*sh);
        let have: Vec<&str> = m.entry_points.iter().map(|e| e.name.as_str()).collect();
        for n in *names {
            assert!(
                have.contains(n),
                "{} lacks entry point {n} (has {have:?})",
                sh.file()
            );
        }
    }
}

#[test]
fn no_float_atomics_in_any_shader() {
    // Determinism rests on fixed-order reductions: atomics are not used at all.
    for sh in Shader::ALL {
        let m = module(sh);
        for (_, ty) in m.types.iter() {
            assert!(
                !matches!(ty.inner, naga::TypeInner::Atomic(_)),
                "{} declares an atomic type",
                sh.file()
            );
        }
    }
}
