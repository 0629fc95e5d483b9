// DINOv2-base's four products per layer (q|k|v, output projection, fc1, fc2) at batch 1
// (M = 257) and 8 (M = 2056). oneDNN's dnnl_sgemm as src/model/kernels/onednn.rs calls it:
// whole (oneDNN's own threads) and split (one block of rows per thread, one single-threaded
// call each: what msg-server runs). Built with -DV3 (oneDNN 3.x), against them: the matmul
// primitive with its weights reordered once into the layout it picks (format_tag_any) and
// the bias fused, which is what OpenVINO runs; and, where the CPU has bf16, the bf16 matmul
// (bf16 A and B, f32 C) that OpenVINO's bf16 hint runs. Threads are OpenMP's (argv[1]).
// bench/onednn_matmul.sh builds and runs it against Debian's oneDNN 2.6 and PyPI's 3.2.
//
//   ./onednn_matmul THREADS ITERS
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <omp.h>
#include <dnnl.h>
static double now(void){struct timespec t;clock_gettime(CLOCK_MONOTONIC,&t);return t.tv_sec+t.tv_nsec*1e-9;}
#define CK(x) do{dnnl_status_t s_=(x); if(s_!=dnnl_success){fprintf(stderr,"%s: %d\n",#x,s_);exit(1);}}while(0)
static float* rnd(size_t n){float*p=aligned_alloc(64,((n*4+63)/64)*64);for(size_t i=0;i<n;i++)p[i]=(float)rand()/RAND_MAX-0.5f;return p;}
int main(int argc,char**argv){
  int threads=argc>1?atoi(argv[1]):2; int iters=argc>2?atoi(argv[2]):20;
  omp_set_num_threads(threads);
  int Ms[2]={257,2056}; int NK[4][2]={{2304,768},{768,768},{3072,768},{768,3072}};
  for(int mi=0;mi<2;mi++){int M=Ms[mi]; double tot_sg=0,tot_sp=0,tot_mm=0,tot_bf=0,fl=0;
   for(int s=0;s<4;s++){int N=NK[s][0],K=NK[s][1];
    float*A=rnd((size_t)M*K),*B=rnd((size_t)N*K),*C=rnd((size_t)M*N),*bias=rnd(N);
    double f=2.0*M*N*K; fl+=f;
    // sgemm: C = A . B^T (B is n x k row-major), the way src/model/kernels/onednn.rs calls it.
    for(int w=0;w<3;w++) CK(dnnl_sgemm('N','T',M,N,K,1.f,A,K,B,K,0.f,C,N));
    double t=now(); for(int i=0;i<iters;i++) CK(dnnl_sgemm('N','T',M,N,K,1.f,A,K,B,K,0.f,C,N)); double sg=(now()-t)/iters; tot_sg+=sg;
    // msg-server's way: the rows split in one block per thread, one single-threaded call each
    // (inside an OpenMP parallel region oneDNN's sgemm does not start threads of its own).
    #define SPLIT() _Pragma("omp parallel num_threads(threads)") { int nt=omp_get_num_threads(),me=omp_get_thread_num(); \
      int r0=(int)((long)M*me/nt), r1=(int)((long)M*(me+1)/nt); \
      if(r1>r0) CK(dnnl_sgemm('N','T',r1-r0,N,K,1.f,A+(size_t)r0*K,K,B,K,0.f,C+(size_t)r0*N,N)); }
    for(int w=0;w<3;w++) SPLIT();
    t=now(); for(int i=0;i<iters;i++) SPLIT(); double sp=(now()-t)/iters; tot_sp+=sp;
    double mm=0;
#ifdef V3
    dnnl_engine_t eng; CK(dnnl_engine_create(&eng,dnnl_cpu,0)); dnnl_stream_t st; CK(dnnl_stream_create(&st,eng,dnnl_stream_default_flags));
    dnnl_memory_desc_t src_md,wu_md,w_md,b_md,d_md;
    dnnl_dims_t sd={M,K},wd={K,N},bd={1,N},dd={M,N};
    CK(dnnl_memory_desc_create_with_tag(&src_md,2,sd,dnnl_f32,dnnl_ab));
    CK(dnnl_memory_desc_create_with_tag(&wu_md,2,wd,dnnl_f32,dnnl_ba)); // K x N viewed from B (n x k)
    CK(dnnl_memory_desc_create_with_tag(&w_md,2,wd,dnnl_f32,dnnl_format_tag_any));
    CK(dnnl_memory_desc_create_with_tag(&b_md,2,bd,dnnl_f32,dnnl_ab));
    CK(dnnl_memory_desc_create_with_tag(&d_md,2,dd,dnnl_f32,dnnl_ab));
    dnnl_primitive_desc_t pd; CK(dnnl_matmul_primitive_desc_create(&pd,eng,src_md,w_md,b_md,d_md,NULL));
    const_dnnl_memory_desc_t wq=dnnl_primitive_desc_query_md(pd,dnnl_query_weights_md,0);
    const char* impl; dnnl_primitive_desc_query(pd,dnnl_query_impl_info_str,0,&impl);
    dnnl_memory_t msrc,mwu,mw,mb,md; CK(dnnl_memory_create(&msrc,src_md,eng,A)); CK(dnnl_memory_create(&mwu,wu_md,eng,B));
    CK(dnnl_memory_create(&mw,wq,eng,DNNL_MEMORY_ALLOCATE)); CK(dnnl_memory_create(&mb,b_md,eng,bias)); CK(dnnl_memory_create(&md,d_md,eng,C));
    dnnl_primitive_desc_t rpd; CK(dnnl_reorder_primitive_desc_create(&rpd,wu_md,eng,wq,eng,NULL)); dnnl_primitive_t rp; CK(dnnl_primitive_create(&rp,rpd));
    dnnl_exec_arg_t ra[2]={{DNNL_ARG_FROM,mwu},{DNNL_ARG_TO,mw}}; CK(dnnl_primitive_execute(rp,st,2,ra)); CK(dnnl_stream_wait(st));
    dnnl_primitive_t p; CK(dnnl_primitive_create(&p,pd));
    dnnl_exec_arg_t args[4]={{DNNL_ARG_SRC,msrc},{DNNL_ARG_WEIGHTS,mw},{DNNL_ARG_BIAS,mb},{DNNL_ARG_DST,md}};
    for(int w=0;w<3;w++){CK(dnnl_primitive_execute(p,st,4,args));} CK(dnnl_stream_wait(st));
    t=now(); for(int i=0;i<iters;i++){CK(dnnl_primitive_execute(p,st,4,args));} CK(dnnl_stream_wait(st)); mm=(now()-t)/iters; tot_mm+=mm;
    if(mi==0&&s==0) printf("matmul impl: %s\n",impl);
    // bf16 inputs, f32 output (what OpenVINO's bf16 hint runs where the CPU has AVX512-BF16
    // or AMX): A and B reordered to bf16 once, outside the timing.
    dnnl_memory_desc_t s16_md,w16_md; double bf=0;
    CK(dnnl_memory_desc_create_with_tag(&s16_md,2,sd,dnnl_bf16,dnnl_ab));
    CK(dnnl_memory_desc_create_with_tag(&w16_md,2,wd,dnnl_bf16,dnnl_format_tag_any));
    dnnl_primitive_desc_t pd16;
    if(dnnl_matmul_primitive_desc_create(&pd16,eng,s16_md,w16_md,b_md,d_md,NULL)==dnnl_success){
      const_dnnl_memory_desc_t w16q=dnnl_primitive_desc_query_md(pd16,dnnl_query_weights_md,0);
      const char* impl16; dnnl_primitive_desc_query(pd16,dnnl_query_impl_info_str,0,&impl16);
      dnnl_memory_t ms16,mw16; CK(dnnl_memory_create(&ms16,s16_md,eng,DNNL_MEMORY_ALLOCATE)); CK(dnnl_memory_create(&mw16,w16q,eng,DNNL_MEMORY_ALLOCATE));
      dnnl_primitive_desc_t r1,r2; dnnl_primitive_t p1,p2;
      CK(dnnl_reorder_primitive_desc_create(&r1,src_md,eng,s16_md,eng,NULL)); CK(dnnl_primitive_create(&p1,r1));
      CK(dnnl_reorder_primitive_desc_create(&r2,wu_md,eng,w16q,eng,NULL)); CK(dnnl_primitive_create(&p2,r2));
      dnnl_exec_arg_t a1[2]={{DNNL_ARG_FROM,msrc},{DNNL_ARG_TO,ms16}}, a2[2]={{DNNL_ARG_FROM,mwu},{DNNL_ARG_TO,mw16}};
      CK(dnnl_primitive_execute(p1,st,2,a1)); CK(dnnl_primitive_execute(p2,st,2,a2)); CK(dnnl_stream_wait(st));
      dnnl_primitive_t q16; CK(dnnl_primitive_create(&q16,pd16));
      dnnl_exec_arg_t a16[4]={{DNNL_ARG_SRC,ms16},{DNNL_ARG_WEIGHTS,mw16},{DNNL_ARG_BIAS,mb},{DNNL_ARG_DST,md}};
      for(int w=0;w<3;w++){CK(dnnl_primitive_execute(q16,st,4,a16));} CK(dnnl_stream_wait(st));
      t=now(); for(int i=0;i<iters;i++){CK(dnnl_primitive_execute(q16,st,4,a16));} CK(dnnl_stream_wait(st)); bf=(now()-t)/iters; tot_bf+=bf;
      if(mi==0&&s==0) printf("bf16 matmul impl: %s\n",impl16);
    }
#endif
    printf("M=%4d N=%4d K=%4d  sgemm %7.3f ms %6.1f GF/s   split sgemm %7.3f ms %6.1f GF/s",M,N,K,sg*1e3,f/sg*1e-9,sp*1e3,f/sp*1e-9);
    if(mm>0) printf("   matmul %7.3f ms %6.1f GF/s",mm*1e3,f/mm*1e-9);
#ifdef V3
    if(bf>0) printf("   bf16 matmul %7.3f ms %6.1f GF/s",bf*1e3,f/bf*1e-9);
#endif
    printf("\n");
    free(A);free(B);free(C);free(bias);}
   printf("M=%d one layer's products: sgemm %.2f ms (%.1f GF/s), split sgemm %.2f ms (%.1f GF/s)",M,tot_sg*1e3,fl/tot_sg*1e-9,tot_sp*1e3,fl/tot_sp*1e-9);
   if(tot_mm>0) printf(", matmul %.2f ms (%.1f GF/s)",tot_mm*1e3,fl/tot_mm*1e-9);
   if(tot_bf>0) printf(", bf16 matmul %.2f ms (%.1f GF/s)",tot_bf*1e3,fl/tot_bf*1e-9);
   printf("\n");}
  return 0;}
