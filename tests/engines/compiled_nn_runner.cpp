// Runs a Keras .h5 model in B-Human's CompiledNN, sample by sample, as a robot does.
//   compiled_nn_runner MODEL.h5 IN.f32 OUT.f32 [REPEATS]
// IN: float32 samples back to back, each the size of input 0 (channels_last). OUT: for each sample,
// every output tensor's floats in the model's output order. Prints the input and output sizes and,
// with REPEATS, the best of REPEATS timed passes over all samples in microseconds per sample.
#include <CompiledNN/CompiledNN.h>
#include <CompiledNN/Model.h>

#include <algorithm>
#include <chrono>
#include <cstdlib>
#include <fstream>
#include <iostream>
#include <iterator>
#include <vector>

int main(int argc, char** argv)
{
  if(argc != 4 && argc != 5)
  {
    std::cerr << "usage: " << argv[0] << " MODEL.h5 IN.f32 OUT.f32 [REPEATS]\n";
    return 2;
  }
  NeuralNetwork::Model model;
  model.load(argv[1]);
  NeuralNetwork::CompiledNN nn;
  nn.compile(model);
  if(!nn.valid() || nn.numOfInputs() != 1)
  {
    std::cerr << argv[1] << ": not compiled, or not one input\n";
    return 1;
  }

  std::ifstream in(argv[2], std::ios::binary);
  const std::vector<char> bytes((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  const std::size_t inputSize = nn.input(0).size();
  if(bytes.size() % (inputSize * sizeof(float)) != 0)
  {
    std::cerr << argv[2] << ": " << bytes.size() << " bytes is no whole number of inputs of " << inputSize << " floats\n";
    return 1;
  }
  const float* samples = reinterpret_cast<const float*>(bytes.data());
  const std::size_t count = bytes.size() / (inputSize * sizeof(float));

  std::ofstream out(argv[3], std::ios::binary);
  for(std::size_t i = 0; i < count; ++i)
  {
    std::copy_n(samples + i * inputSize, inputSize, nn.input(0).data());
    nn.apply();
    for(std::size_t o = 0; o < nn.numOfOutputs(); ++o)
      out.write(reinterpret_cast<const char*>(nn.output(o).data()), nn.output(o).size() * sizeof(float));
  }
  std::cout << "input " << inputSize << " outputs";
  for(std::size_t o = 0; o < nn.numOfOutputs(); ++o)
    std::cout << " " << nn.output(o).size();
  std::cout << "\n";
  if(argc == 5 && count > 0)
  {
    double best = 1e300;
    for(int repeat = std::atoi(argv[4]); repeat > 0; --repeat)
    {
      const auto start = std::chrono::steady_clock::now();
      for(std::size_t i = 0; i < count; ++i)
      {
        std::copy_n(samples + i * inputSize, inputSize, nn.input(0).data());
        nn.apply();
      }
      const std::chrono::duration<double, std::micro> took = std::chrono::steady_clock::now() - start;
      best = std::min(best, took.count() / static_cast<double>(count));
    }
    std::cout << "us_per_sample " << best << "\n";
  }
  return out ? 0 : 1;
}
